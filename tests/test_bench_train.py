"""bench/bench_train.py --peer sb3: SB3's DQN gets our settings and does our number of updates."""
import pathlib
import sys

import pytest
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "bench"))
import bench_train  # noqa: E402
import dqn_racer  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402

# 36 pixels: the smallest side the Nature CNN takes; 300 learning steps after 64 random ones
TINY = dict(total_steps=364, learning_starts=64, replay_size=364, obs_size=36, target_period=10,
            eps_decay_steps=1, threads=1)


def test_missing_sb3_fails_with_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # find_spec: not installed
    monkeypatch.setattr(sys, "argv", ["bench_train.py", "--peer", "sb3"])
    with pytest.raises(SystemExit, match=r"^--peer sb3 needs Stable-Baselines3: pip install"):
        bench_train.main()


def test_sb3_peer_matches_our_settings_and_update_count():
    pytest.importorskip("stable_baselines3")
    args = dqn_racer.Args(**TINY)
    plumbing.seed_everything(args.seed, torch.device("cpu"), args.threads)
    model = bench_train.sb3_dqn(args)
    racer = model.env.envs[0].unwrapped
    assert (racer.x_bound, racer.start_position, racer.observation_space.shape) == (
        1.0, "random", (36, 36, 3))  # our trainer's env, not Racer-v0's defaults (0.8, 0.0)
    assert model.observation_space.shape == (3, 36, 36)  # SB3 moved the channels first
    assert (model.buffer_size, model.learning_starts, model.batch_size, model.gamma) == (
        364, 64, 32, 0.99)
    assert model.target_update_interval == 10 * 4  # our period counts updates, SB3's env steps
    model.learn(total_timesteps=args.total_steps)
    assert model.exploration_rate == args.eps_end  # our bench's epsilon from the first step
    assert model._n_updates == (364 - 64) // 4  # one update per 4 steps once learning starts


def test_sb3_peer_returns_positive_rates():
    pytest.importorskip("stable_baselines3")
    args = dqn_racer.Args(**TINY)
    plumbing.seed_everything(args.seed, torch.device("cpu"), args.threads)
    steps_per_second, steps_per_cpu_second = bench_train.sb3_steps_per_second(args)
    assert steps_per_second > 0 and steps_per_cpu_second > 0
