"""The learning levers beside plain DQN: random shifts of the pixels (DrQ), the dueling head
(eq. 11), and n-step returns (eq. 10) in a whole run. The n-step targets themselves are checked
against a step-by-step walk of the replay in test_dqn_replay.py."""
import numpy as np
import pytest
import torch

import trainer_plumbing as plumbing

from test_dqn_run import SMALL, metrics_rows, same_weights


def slow_shift(state, pad, top, left):
    """One state moved by (top - pad, left - pad), the border repeated, pixel by pixel."""
    height, width, _ = state.shape
    out = np.empty_like(state)
    for y in range(height):
        for x in range(width):
            out[y, x] = state[min(max(y + top - pad, 0), height - 1),
                              min(max(x + left - pad, 0), width - 1)]
    return out


def test_random_shift_moves_each_state_by_its_own_draw(dqn):
    rng = np.random.default_rng(0)
    states = rng.integers(0, 256, (6, 12, 10, 8), dtype=np.uint8)  # history 4 of 2 channels
    shifted = dqn.random_shift(states, 3, np.random.default_rng(7))
    top, left = np.random.default_rng(7).integers(0, 7, size=(2, 6))
    assert shifted.shape == states.shape and shifted.dtype == np.uint8
    for j in range(6):
        assert np.array_equal(shifted[j], slow_shift(states[j], 3, top[j], left[j])), (
            f"state {j}: a shift of ({top[j] - 3}, {left[j] - 3}) pixels with the edge repeated, "
            f"the same for all its stacked frames")


def test_random_shift_draws_every_offset_up_to_pad(dqn):
    """Shifts of -4..4 pixels each way, drawn per sample; pad 0 changes nothing."""
    ramp = np.tile(np.arange(84, dtype=np.uint8)[None, :, None], (84, 1, 3))[None] + 50
    shifted = dqn.random_shift(np.repeat(ramp, 400, axis=0), 4, np.random.default_rng(1))
    offsets = shifted[:, 42, 42, 0].astype(int) - ramp[0, 42, 42, 0]
    assert set(offsets) == set(range(-4, 5)), "every shift in [-4, 4] must be drawn, no other"
    assert np.array_equal(dqn.random_shift(ramp, 0, np.random.default_rng(1)), ramp)


def test_dueling_q_values_known_answer_and_identifiable(dqn):
    value = torch.tensor([[1.0], [-2.0]])
    advantages = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 3.0]])
    q = dqn.dueling_q_values(value, advantages)
    assert q.tolist() == [[0.0, 1.0, 2.0], [-3.0, -3.0, 0.0]], "V + A - mean A, eq. (11)"
    assert torch.equal(dqn.dueling_q_values(value, advantages + 5.0), q), (
        "a constant added to every advantage cancels: the level of Q is V's alone")


def test_dueling_network_mean_q_is_the_state_value(dqn):
    torch.manual_seed(0)
    net = dqn.make_network({"obs_mode": "rgb", "history": 1, "action_set": "9", "obs_size": 36,
                            "dueling": True}, torch.device("cpu"))
    states = torch.randint(0, 256, (5, 36, 36, 3), dtype=torch.uint8)
    q = net(states)
    features = net.features(states.permute(0, 3, 1, 2).float() / 255.0)
    assert q.shape == (5, 9)
    assert torch.allclose(q.mean(dim=1), net.value(features).squeeze(1), atol=1e-6), (
        "with the mean subtracted, the mean over actions of Q(s, .) is V(s)")


def test_old_checkpoints_without_dueling_load_as_the_plain_head(dqn, tmp_path):
    """A checkpoint written before --dueling existed (its config has no such key)."""
    content = plumbing.read_verified("checkpoints/racer.pt", "checkpoint")
    del content["config"]["dueling"], content["config"]["args"]["dueling"]
    plumbing.save_verified(str(tmp_path / "old.pt"), "checkpoint", content)
    weights, config = plumbing.load_weights(str(tmp_path / "old.pt"))
    assert config["dueling"] is False
    dqn.make_network(config, torch.device("cpu")).load_state_dict(weights)


LEVERS = ["--n-step", "3", "--augment", "shift", "--dueling", "--history", "4",
          "--total-steps", "300"]


def test_levers_train_and_resume_exactly(dqn, tmp_path):
    """n-step returns, shifts and the dueling head together: a run stopped at step 150 and
    resumed writes the metrics and weights of the uninterrupted run."""
    def run(name, *flags):
        return dqn.main([*SMALL, "--runs-dir", str(tmp_path), "--run-name", name, *LEVERS, *flags])

    whole = run("whole", "--checkpoint-every", "300")
    run("split", "--checkpoint-every", "150", "--total-steps", "150")
    resumed = dqn.main(["--resume", str(tmp_path / "split"), "--total-steps", "300"])
    assert whole["updates"] == resumed["updates"] == (300 - 100) // 4
    assert metrics_rows(tmp_path / "split") == metrics_rows(tmp_path / "whole")
    assert same_weights(dqn, tmp_path / "split" / "last.pt", tmp_path / "whole" / "last.pt")
    _, config = plumbing.load_weights(str(tmp_path / "whole" / "last.pt"))
    assert config["dueling"] is True, "the checkpoint's config names the dueling head"


def test_shifts_are_for_the_update_only(dqn, tmp_path, monkeypatch):
    """The agent acts on the frames as the env gives them; only sampled minibatches move."""
    seen, sampled = [], []
    q_values, sample = dqn.q_values, dqn.UniformReplay.sample

    def recording_q_values(q_net, state, device):
        seen.append(state.copy())
        return q_values(q_net, state, device)

    def recording_sample(self, *a, **kw):
        batch = sample(self, *a, **kw)
        sampled.append(batch.states)
        return batch

    monkeypatch.setattr(dqn, "q_values", recording_q_values)
    monkeypatch.setattr(dqn.UniformReplay, "sample", recording_sample)
    dqn.main([*SMALL, "--runs-dir", str(tmp_path), "--run-name", "shift", "--augment", "shift",
              "--total-steps", "200", "--eval-every", "1000"])
    stored = {frame.tobytes() for frame in np.load(next((tmp_path / "shift").glob(
        "replay_frames_*.npy")))}
    assert seen and all(state.tobytes() in stored for state in seen), (
        "every state the agent acted on must be a frame from the env, unshifted")
    moved = sum(state.tobytes() not in stored for batch in sampled for state in batch)
    assert moved > 0.5 * sum(len(batch) for batch in sampled), (
        "most sampled states must be shifted (8 of 81 draws are no shift)")


def test_large_margin_loss_known_answers(dqn):
    """Eq. (12) by hand with margin 0.8: max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)."""
    q = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 2.5], [5.0, 0.0, 0.0], [0.0, 4.0, 1.0]])
    loss = dqn.large_margin_loss(q, torch.tensor([2, 2, 0, 0]), 0.8)
    assert loss.tolist() == pytest.approx([0.0, 0.3, 0.0, 4.8]), (
        "0 where a_E leads by the margin or more; 2.8 - 2.5 where it leads by only 0.5; "
        "4 + 0.8 - 0 where another action leads")
    q.requires_grad_(True)
    dqn.large_margin_loss(q, torch.tensor([2, 2, 0, 0]), 0.8).sum().backward()
    assert q.grad.tolist() == [[0, 0, 0], [0, 1, -1], [0, 0, 0], [-1, 1, 0]], (
        "the gradient raises Q(s, a_E) and lowers the action that beats it, nothing else")


def test_late_learning_rate_known_answers(dqn):
    """lr until the decay starts, then a straight line to 0 at the last step; 0: constant."""
    lr = dqn.late_learning_rate
    assert [lr(step, 1e-4, 100_000, 150_000) for step in (0, 100_000, 125_000, 150_000)] == (
        pytest.approx([1e-4, 1e-4, 5e-5, 0.0])), "1e-4 up to step 100,000, half of it halfway"
    assert lr(149_999, 1e-4, 0, 150_000) == 1e-4, "decay_start 0: the rate never falls"


def saved_learning_rates(run_dir):
    """The optimizer's rate per parameter group in a run's resume.pt: that of its last update."""
    resume = plumbing.read_verified(str(run_dir / "resume.pt"), "resume file")
    return [group["lr"] for group in resume["optimizer"]["param_groups"]]


def test_training_sets_the_falling_learning_rate(dqn, tmp_path, monkeypatch):
    """Each update uses the rate of its step: after the last update (step 300) it is 0, and a
    run stopped at step 200 and resumed gives the uninterrupted run's weights."""
    flags = [*SMALL, "--lr-decay-start", "150", "--total-steps", "300", "--runs-dir",
             str(tmp_path), "--checkpoint-every", "300"]
    dqn.main([*flags, "--run-name", "whole"])
    progress = plumbing.RunFolder.progress

    def stop_at_200(self, state):  # as if Ctrl-C came at step 200
        progress(self, state)
        if state.step == 200:
            self.stop.received = "SIGINT"

    monkeypatch.setattr(plumbing.RunFolder, "progress", stop_at_200)
    assert dqn.main([*flags, "--run-name", "split"])["step"] == 200
    monkeypatch.setattr(plumbing.RunFolder, "progress", progress)
    dqn.main(["--resume", str(tmp_path / "split")])
    assert same_weights(dqn, tmp_path / "split" / "last.pt", tmp_path / "whole" / "last.pt")
    rates = saved_learning_rates(tmp_path / "whole")
    assert rates == [0.0], f"the update at step 300 of 300 runs at rate 0, got {rates}"


def test_a_run_that_ends_before_the_decay_keeps_its_rate(dqn, tmp_path):
    """The default --lr-decay-start (50,000) lies past a short run's end: its rate stays lr."""
    lr = dqn.late_learning_rate
    assert [lr(step, 1e-4, 500, 300) for step in (0, 150, 300)] == [1e-4] * 3
    summary = dqn.main([*SMALL, "--runs-dir", str(tmp_path), "--run-name", "run",
                        "--total-steps", "300"])
    rates = saved_learning_rates(tmp_path / "run")
    default = dqn.Args()
    assert summary["step"] == 300 and rates == [default.learning_rate], (
        f"a 300-step run with --lr-decay-start {default.lr_decay_start} ends at lr, got {rates}")
