"""Deep Q-learning from demonstrations (DQfD): the teacher's transitions stay in a replay of
their own for the whole run, never overwritten, a fixed share of every minibatch, kept exactly
across a resume; pre-training on them alone; the large-margin loss (12) on them only; files
recorded with other settings or damaged are refused in one line."""
import numpy as np
import pytest
import torch

import trainer_plumbing as plumbing
from sim.recording import RecordEpisodes, load_episodes, save_episodes

from test_dqn_run import SMALL, metrics_rows, same_weights

TEACHER_ACTION = 2  # of the 3 actions: always the same one, so imitation is easy to see


@pytest.fixture(scope="module")
def demo_file(dqn, tmp_path_factory):
    """Three short episodes of a teacher that always takes TEACHER_ACTION, in SMALL's env."""
    args = plumbing.parse_settings(dqn.Args, dqn.make_network, SMALL)[0]
    recorder = RecordEpisodes(dqn.make_env(args))
    for episode in range(3):
        recorder.reset(seed=50 + episode, options={"start_position": "random"})
        for _ in range(40):
            if recorder.step(TEACHER_ACTION)[2]:
                break
    path = tmp_path_factory.mktemp("demos") / "teacher.npz"
    save_episodes(str(path), recorder.episodes(), recorder.settings)
    return path


def train(dqn, tmp_path, name, demo_file, *flags):
    return dqn.main([*SMALL, "--runs-dir", str(tmp_path), "--run-name", name,
                     "--demos", str(demo_file), *flags])


def test_minibatches_hold_the_demo_ratio_flagged(dqn, demo_file, tmp_path):
    args = plumbing.parse_settings(dqn.Args, dqn.make_network, [
        *SMALL, "--demos", str(demo_file), "--demo-ratio", "0.25", "--batch-size", "8"])[0]
    state = dqn.TrainingState(args, torch.device("cpu"))
    state.start_episode(seed=1)
    for _ in range(30):
        obs, reward, terminated, _, _ = state.env.step(0)
        state.store(0, obs, reward, terminated)
    demo_frames = {frame.tobytes() for frame in state.demos.frames}
    assert state.demo_batch == 2
    for _ in range(20):
        batch = dqn.sample_minibatch(state, args, 1.0, state.demo_batch)
        assert batch.demonstration.tolist() == [False] * 6 + [True] * 2, (
            "round(0.25 * 8) = 2 of each minibatch are the teacher's, flagged, after the agent's")
        assert all(s.tobytes() in demo_frames for s in batch.next_states[6:]), (
            "the flagged samples come from the demonstrations")
        assert (batch.actions[6:] == TEACHER_ACTION).all() and (batch.actions[:6] == 0).all()


def test_learn_adds_the_margin_loss_on_demonstrations_only(dqn):
    torch.manual_seed(0)
    args = dqn.Args(obs_size=36, batch_size=4, demo_weight=0.5, demo_margin=0.8)
    q_net = dqn.QNetwork(3, 3, 36)
    states = torch.randint(0, 256, (4, 36, 36, 3), dtype=torch.uint8).numpy()
    actions = np.array([0, 1, 2, 1])
    batch = dqn.Batch(states, actions, np.zeros(4, np.float32), states, np.ones(4, np.float32),
                      np.ones(4, np.float32), np.arange(4), np.ones(4, np.int64))
    flagged = np.array([False, True, False, True])

    def loss(demonstration):
        net = dqn.QNetwork(3, 3, 36)
        net.load_state_dict(q_net.state_dict())
        optimizer = dqn.make_optimizer(args, net.parameters())
        return dqn.learn(net, net, optimizer, batch._replace(demonstration=demonstration), args,
                         torch.device("cpu")).loss

    with torch.no_grad():
        margin = dqn.large_margin_loss(q_net(torch.from_numpy(states))[flagged],
                                       torch.from_numpy(actions[flagged]), 0.8).mean().item()
    assert loss(flagged) - loss(None) == pytest.approx(0.5 * margin, rel=1e-5), (
        "the loss is the TD loss plus demo_weight times the mean margin loss (12) of the "
        "demonstrations in the minibatch")
    assert loss(np.zeros(4, bool)) == pytest.approx(loss(None)), "no teacher, no margin term"


def test_pretraining_imitates_the_teacher(dqn, demo_file, tmp_path):
    """200 updates on the teacher's transitions alone, before the agent acts: the greedy action
    on the teacher's own states is the teacher's, by the margin."""
    summary = train(dqn, tmp_path, "pre", demo_file, "--demo-pretrain-steps", "200",
                    "--learning-starts", "100", "--total-steps", "100", "--checkpoint-every",
                    "100")
    assert 0 < summary["pretrain_seconds"] < summary["wall_seconds"], (
        "summary.json times the pre-training: from the run's start to its first agent step")
    weights, config = plumbing.load_weights(str(tmp_path / "pre" / "last.pt"))
    net = dqn.make_network(config, torch.device("cpu"))
    net.load_state_dict(weights)
    episodes, _ = load_episodes(str(tmp_path / "pre" / plumbing.DEMOS_COPY))
    frames = torch.from_numpy(np.concatenate([episode.frames[:-1] for episode in episodes]))
    with torch.no_grad():
        chosen = net(frames).argmax(dim=1)
    assert (chosen == TEACHER_ACTION).float().mean() > 0.95, (
        "after pre-training with the large-margin loss the agent must choose the teacher's "
        "action on the teacher's states")


def test_demonstrations_survive_the_run_and_resume_exactly(dqn, demo_file, tmp_path):
    """The agent's replay wraps (500 frames, 400 steps) while the teacher's transitions stay as
    recorded; a run stopped and resumed from its folder, the demo file gone, matches the
    uninterrupted one."""
    flags = ["--demo-pretrain-steps", "20", "--n-step", "3"]
    train(dqn, tmp_path, "whole", demo_file, *flags, "--total-steps", "600",
          "--checkpoint-every", "600")
    copy = tmp_path / "demo_copy.npz"
    copy.write_bytes(demo_file.read_bytes())
    train(dqn, tmp_path, "split", copy, *flags, "--total-steps", "300", "--checkpoint-every",
          "300")
    copy.unlink()  # a resumed run learns from the copy its folder keeps
    dqn.main(["--resume", str(tmp_path / "split"), "--total-steps", "600"])
    assert metrics_rows(tmp_path / "split") == metrics_rows(tmp_path / "whole")
    assert same_weights(dqn, tmp_path / "split" / "last.pt", tmp_path / "whole" / "last.pt")
    args = plumbing.parse_settings(dqn.Args, dqn.make_network, [
        "--resume", str(tmp_path / "whole"), "--total-steps", "601"])[0]
    state = dqn.TrainingState(args, torch.device("cpu"))
    state.start_episode(seed=args.seed)  # as RunFolder does before it restores a run
    plumbing.load_resume(str(tmp_path / "whole"), state, args)
    recorded, _ = load_episodes(str(demo_file))
    assert state.replay.num_added > state.replay.capacity, "the agent's replay has wrapped"
    assert np.array_equal(state.demos.frames,
                          np.concatenate([episode.frames for episode in recorded])), (
        "the teacher's frames are never overwritten")
    assert np.array_equal(state.demos.actions[~state.demos.episode_start],
                          np.concatenate([episode.actions for episode in recorded]))


def test_demonstrations_of_other_settings_or_damaged_are_refused(dqn, demo_file, tmp_path,
                                                                 capsys):
    with pytest.raises(SystemExit) as stop:
        train(dqn, tmp_path, "other", demo_file, "--obs-size", "40")
    assert stop.value.code == 2
    message = capsys.readouterr().err.strip()
    assert "observation width 36" in message and "40" in message and "\n" not in message
    damaged = tmp_path / "damaged.npz"
    data = bytearray(demo_file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    with pytest.raises(SystemExit) as stop:
        train(dqn, tmp_path, "damaged", damaged)
    assert stop.value.code == 2 and str(damaged) in capsys.readouterr().err
    assert not (tmp_path / "other").exists(), "refused before the run folder is made"
