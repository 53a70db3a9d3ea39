"""Stable-Baselines3's DQN as a peer of dqn_racer.py, scored by dqn_racer.py's own evaluation.

    python experiments/sb3_peer.py --seed 1 --runs-dir runs/levers --run-name sb3_s1

It trains SB3's `DQN("CnnPolicy")` with the README's settings, those a student would copy: the
trainer's env (Racer-v0, random starts, off the road at |x| > 1, 5,000-step episodes) and
schedule (replay 100,000, learning from step 5,000, epsilon to 0.01 over 25,000 steps, an update
every 4 steps, the target copied every 1,000 steps, Adam at 1e-4, gamma 0.99; SB3's own Huber
loss and gradient clipping at 10). It writes a run folder as the trainer does, so
experiments/study_report.py and sweep.py's report score both alike: config.json,
evaluations.csv (every --eval-every steps dqn_racer.py's greedy evaluation: 10 episodes from the
line and 10 diverse ones, seeds 100-109), step_<N>.zip (SB3's own files), the held-out scores
heldout_<label>.json (40 diverse episodes, seeds 200-239, at 50,000 and 75,000 steps and at the
end) and summary.json. SB3 keeps no exact resume state: a stopped run starts again at step 0.
Needs the `sb3` extra.
"""
import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))
import dqn_racer  # noqa: E402
import study_report  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402


class SB3QNetwork(torch.nn.Module):
    """SB3's Q-network behind dqn_racer.py's input, uint8 states (B, H, W, C): SB3 takes channels
    first and scales to [0, 1] itself."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, states):
        return self.model.q_net(states.permute(0, 3, 1, 2))


def make_model(args):
    import gymnasium as gym
    from stable_baselines3 import DQN

    import sim  # noqa: F401  (registers Racer-v0)

    env = gym.make("Racer-v0", x_bound=1.0, max_steps=5000, start_position="random")
    return DQN("CnnPolicy", env, buffer_size=100_000, learning_starts=5_000, batch_size=32,
               train_freq=4, target_update_interval=1_000, learning_rate=1e-4, gamma=0.99,
               exploration_fraction=25_000 / 150_000, exploration_final_eps=0.01,
               seed=args.seed, verbose=0, device="cpu")


def evaluation_callback(args, folder):
    """An SB3 callback: every eval_every steps save the model, run dqn_racer.py's evaluation
    and write its evaluations.csv row; at the scored steps also the held-out test."""
    from stable_baselines3.common.callbacks import BaseCallback

    trainer_args = dqn_racer.Args(seed=args.seed, threads=1)
    device = torch.device("cpu")
    log = plumbing.CsvLog(os.path.join(folder, "evaluations.csv"), plumbing.EVALUATIONS)

    class Evaluate(BaseCallback):
        def _on_step(self):
            step = self.num_timesteps
            scored = step in (*study_report.SCORED_STEPS, args.total_steps)
            if step % args.eval_every and not scored:  # 75,000 is no multiple of 10,000
                return True
            self.model.save(os.path.join(folder, f"step_{step}.zip"))
            q_net = SB3QNetwork(self.model).eval()
            if step % args.eval_every == 0:
                totals = dqn_racer.greedy_evaluation(q_net, trainer_args, device)
                line, diverse = totals["line"], totals["diverse"]
                log.write([step, *(line[name] for name in plumbing.LINE_COLUMNS),
                           *(diverse[name] for name in plumbing.DIVERSE_COLUMNS)])
                print(f"step {step}: {line['episodes_with_a_lap']}/10 laps from the line, "
                      f"{diverse['episodes_with_a_lap']}/10 diverse", flush=True)
            if scored:
                heldout = dataclasses.replace(
                    trainer_args, eval_starts="diverse", episodes=study_report.HELDOUT_EPISODES,
                    seed=study_report.HELDOUT_SEED)
                total = dqn_racer.drive_episodes(heldout, dqn_racer.greedy_policy(q_net, device),
                                                 "sb3", quiet=True)["total"]
                label = "last" if step == args.total_steps else f"step_{step}"
                study_report.write_heldout(folder, label, step, total)
            return True

    return Evaluate(), log


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--total-steps", type=int, default=150_000)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--runs-dir", default="runs")
    parser.add_argument("--run-name", default="")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.total_steps <= 0 or args.eval_every <= 0 or args.total_steps % args.eval_every:
        parser.error("--total-steps must be a positive multiple of --eval-every")
    folder = os.path.join(args.runs_dir, args.run_name or f"sb3_s{args.seed}")
    os.makedirs(folder, exist_ok=True)
    torch.set_num_threads(args.threads)
    with open(os.path.join(folder, "config.json"), "w") as f:
        json.dump({"peer": "stable-baselines3 DQN", **vars(args)}, f, indent=2)
    start = time.perf_counter()
    model = make_model(args)
    callback, log = evaluation_callback(args, folder)
    model.learn(total_timesteps=args.total_steps, callback=callback)
    log.close()
    with open(os.path.join(folder, "summary.json"), "w") as f:
        json.dump({"run_dir": folder, "step": args.total_steps, "interrupted": False,
                   "wall_seconds": time.perf_counter() - start,
                   "peak_rss_mb": plumbing.peak_rss_mb()}, f, indent=2)


if __name__ == "__main__":
    main()
