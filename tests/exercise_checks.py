"""The graders of the ten exercises (exercises/README.md). Each check_N(m) tries module m's
function on inputs whose answer is known and, where the result is wrong, says which classic
mistake it matches, without giving away the formula. tests/test_exercises.py runs them on the
module under test; tests/test_exercise_kit.py shows each diagnosis on a planted mistake."""
import copy
import dataclasses

import numpy as np
import torch


def close(a, b, tol=1e-5):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and np.allclose(a, b, atol=tol, rtol=tol)


def as_numpy(value):
    return value.detach().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)


def grade(got, expected, mistakes, what):
    """Fail with the diagnosis of the first mistake `got` matches, or a general message."""
    got = as_numpy(got)
    if close(got, expected):
        return
    for wrong, diagnosis in mistakes:
        if close(got, wrong):
            raise AssertionError(f"{what}: {diagnosis}")
    raise AssertionError(f"{what}: got {np.round(got, 4).tolist()} on a hand-computed example, "
                         f"expected {np.round(np.asarray(expected), 4).tolist()}")


T = torch.tensor


def check_1(m):
    """q_learning_target, eqs. (2)/(3)."""
    rewards, terminated = T([1.0, 0.0, -1.0]), T([0.0, 1.0, 0.0])
    next_q = T([[1.0, 2.0], [3.0, 4.0], [5.0, -6.0]])
    got = m.q_learning_target(rewards, terminated, 0.9, next_q)
    grade(got, [2.8, 0.0, 3.5], [
        ([2.8, 3.6, 3.5], "a transition that ended its episode (terminated = 1) still "
                          "bootstraps from Q^(s'): its target must be its reward alone"),
        ([1.9, 0.0, -0.1], "your target takes the mean over actions; eq. (3) takes the best "
                           "next action's value"),
        ([1.9, 0.0, -6.4], "your target takes the worst next action's value, not the best"),
        ([3.0, 0.0, 4.0], "your target ignores the discount gamma"),
    ], "q_learning_target")
    truncated = m.q_learning_target(T([1.0]), T([0.0]), 0.5, T([[4.0, 2.0]]))
    grade(truncated, [3.0], [], "q_learning_target on a step cut off by a time limit")


def check_2(m):
    """UniformReplay._frame_numbers: states at episode starts repeat the first frame."""
    replay = m.UniformReplay(20, (1, 1, 1), history=3, seed=0)
    for k in range(12):
        replay.add(np.full((1, 1, 1), k, np.uint8), 0, 0.0, False, episode_start=k in (0, 5))
    k = np.array([6, 8, 2, 5])
    got = np.asarray(replay._frame_numbers(k))
    expected = [[6, 5, 5, 5], [8, 7, 6, 5], [2, 1, 0, 0], [5, 4, 3, 2]]
    wrong_walk = [[6, 5, 4, 3], [8, 7, 6, 5], [2, 1, 0, -1], [5, 4, 3, 2]]
    grade(got, expected, [
        (wrong_walk, "your walk back crosses episode starts: at an episode's first frame the "
                     "state must repeat that frame, not reach into the episode before"),
        (np.asarray(expected)[:, ::-1], "your columns are oldest first; column 0 must be s' "
                                        "'s newest frame, k itself"),
    ], "UniformReplay._frame_numbers (history 3, episodes starting at frames 0 and 5)")


def check_3(m):
    """double_dqn_target, eq. (4)."""
    rewards, terminated = T([0.0, 1.0, 2.0]), T([0.0, 0.0, 1.0])
    online = T([[1.0, 5.0], [3.0, 0.0], [0.0, 9.0]])
    target = T([[10.0, 2.0], [4.0, 8.0], [7.0, 7.0]])
    got = m.double_dqn_target(rewards, terminated, 1.0, online, target)
    grade(got, [2.0, 5.0, 2.0], [
        ([10.0, 9.0, 2.0], "your target equals eq. (3): the target net chose the next action. "
                           "In eq. (4) the net that chooses is not the net that values"),
        ([5.0, 4.0, 2.0], "your target values the next action with the online net; in eq. (4) "
                          "one net chooses and the other one values"),
        ([2.0, 5.0, 9.0], "a transition that ended its episode (terminated = 1) still "
                          "bootstraps: its target must be its reward alone"),
        ([8.0, 9.0, 2.0], "your target picks the action with the target net and values it with "
                          "the online net: the roles are swapped"),
    ], "double_dqn_target")
    ties = m.double_dqn_target(T([0.0]), T([0.0]), 1.0, T([[2.0, 2.0]]), T([[1.0, 3.0]]))
    grade(ties, [1.0], [([3.0], "on a tie of the online values the lowest action index must "
                                "be chosen (torch.argmax does)")], "double_dqn_target on a tie")


def check_4(m):
    """td_errors, eq. (6)."""
    got = m.td_errors(T([1.0, -2.0, 0.5, 4.0]), T([3.0, -1.0, 0.5, 1.0]))
    grade(got, [-2.0, -1.0, 0.0, 3.0], [
        ([2.0, 1.0, 0.0, -3.0], "your TD error has the opposite sign: eq. (6) measures how far "
                                "the target lies above the prediction"),
        ([2.0, 1.0, 0.0, 3.0], "your TD error is an absolute value; eq. (6) keeps its sign "
                               "(prioritized replay takes |delta| itself)"),
    ], "td_errors(targets [1, -2, 0.5, 4], Q(s, a) [3, -1, 0.5, 1])")


def losses_at(loss, xs, weights=None):
    return [float(loss(T([x]), None if weights is None else T([w]))) for x, w in
            zip(xs, weights or [None] * len(xs))]


XS = [0.0, 0.5, -0.5, 1.0, 2.0, -3.0]


def check_loss(loss, name, expected, mistakes):
    """A loss of single samples XS against known answers, then of a batch: mean and weights."""
    grade(losses_at(loss, XS), expected, mistakes, f"{name} of one sample x in {XS}")
    check_weights_and_mean(loss, name, [expected[1], expected[4]])


def check_5(m):
    """huber_loss: threshold 1, weighted, batch mean."""
    paper = [0.0, 0.25, 0.25, 1.0, 2.0, 3.0]
    check_loss(m.huber_loss, "huber_loss", [0.0, 0.125, 0.125, 0.5, 1.5, 2.5], [
        (paper, "your loss is the paper's min(|x|, x^2) of eq. (5): the Huber loss's quadratic "
                "part has a factor 1/2"),
        ([0.0, 0.25, 0.25, 1.0, 1.5, 2.5], "your quadratic part lacks its factor 1/2 (the two "
                                           "parts then do not meet at |x| = 1)"),
        ([0.0, 0.125, 0.125, 0.5, 2.0, 4.0], "the quadratic part must end at |x| = 1 (yours "
                                             "ends at 2)"),
    ])


def check_6(m):
    """paper_loss, eq. (5): min(|x|, x^2), weighted, batch mean."""
    huber = [0.0, 0.125, 0.125, 0.5, 1.5, 2.5]
    check_loss(m.paper_loss, "paper_loss", [0.0, 0.25, 0.25, 1.0, 2.0, 3.0], [
        (huber, "your loss is the true Huber loss; eq. (5) has no factor 1/2"),
        ([0.0, 0.25, 0.25, 1.0, 4.0, 9.0], "your loss keeps growing as x^2 beyond |x| = 1; "
                                           "eq. (5) grows linearly there"),
    ])


def check_weights_and_mean(loss, name, values):
    """values: the loss of x = 0.5 and of x = 2 alone."""
    x = T([0.5, 2.0])
    grade(float(loss(x)), np.mean(values), [
        (np.sum(values), "average over the batch, do not sum")], f"{name} of the batch [0.5, 2]")
    weighted = float(loss(x, T([2.0, 0.0])))
    grade(weighted, values[0], [(np.mean(values), "your loss ignores the importance weights")],
          f"{name} of the batch [0.5, 2] with weights [2, 0]")


def check_7(m):
    """importance_weights of rank-based prioritized replay."""
    ranks = np.array([1, 2, 4, 7])
    got = m.importance_weights(ranks, 0.7, 0.5)
    expected = (ranks / 7.0) ** 0.35
    inverted = "rank 1, the most often replayed transition, must get the smallest weight"
    grade(got, expected, [
        (1 / expected, f"{inverted}; yours gets the largest"),
        ((1 / ranks) ** 0.35, f"{inverted}; yours gets the largest"),
        (ranks ** 0.35, "the largest weight of a batch must be exactly 1 (normalise by it)"),
        ((ranks / 7.0) ** 0.5, "your weights ignore alpha"),
        ((ranks / 7.0) ** 0.7, "your weights ignore beta"),
    ], "importance_weights(ranks [1, 2, 4, 7], alpha 0.7, beta 0.5)")
    got = np.asarray(got)
    assert got.dtype == np.float32, "importance_weights must return float32 (the batch's dtype)"
    assert float(np.max(m.importance_weights(np.array([3, 5]), 0.7, 1.0))) == 1.0, (
        "importance_weights: the largest weight of a batch must be exactly 1")


def check_8(m):
    """linear_beta: from beta0 to 1, never above."""
    what = "linear_beta(step 0, 50, 100, 250; beta0 0.4, total_steps 100)"
    got = [m.linear_beta(step, 0.4, 100) for step in (0, 50, 100, 250)]
    if got[3] > 1.0 + 1e-9:
        raise AssertionError(f"{what}: your beta passes 1 after total_steps ({got[3]:.3f}); "
                             f"it must stop at 1")
    grade(got, [0.4, 0.7, 1.0, 1.0], [
        ([0.0, 0.5, 1.0, 1.0], "your beta starts at 0, not at beta0"),
    ], what)


def check_9(m):
    """linear_epsilon: from start to end over decay_steps, then constant."""
    what = "linear_epsilon(step 0, 50, 100, 300; start 1, end 0.1, decay_steps 100)"
    got = [m.linear_epsilon(step, 1.0, 0.1, 100) for step in (0, 50, 100, 300)]
    if got[3] < 0.1 - 1e-9:
        raise AssertionError(f"{what}: your epsilon keeps falling after decay_steps ({got[3]:.3f} "
                             f"at step 300; the original project's bug): it must stay at end")
    grade(got, [1.0, 0.55, 0.1, 0.1], [
        ([0.1, 0.55, 1.0, 1.0], "your epsilon rises; it falls from start to end"),
        ([1.0, 0.5, 0.0, 0.0], "your epsilon ends at 0, not at end"),
    ], what)


def learn_setting(m, **changes):
    """A tiny learning step: 36x36 RGB states, 3 actions, the same weights every call."""
    args = dataclasses.replace(m.Args(obs_size=36), **changes)
    torch.manual_seed(0)
    q_net = m.make_network({"obs_mode": "rgb", "history": 1, "action_set": "3", "obs_size": 36},
                           torch.device("cpu"))
    target_net = copy.deepcopy(q_net)
    for p in target_net.parameters():
        p.data.mul_(0.5)
    rng = np.random.default_rng(1)
    batch = m.Batch(rng.integers(0, 256, (8, 36, 36, 3), dtype=np.uint8),
                    rng.integers(0, 3, 8), rng.normal(size=8).astype(np.float32),
                    rng.integers(0, 256, (8, 36, 36, 3), dtype=np.uint8),
                    (rng.random(8) < 0.3).astype(np.float32),
                    rng.uniform(0.1, 1.0, 8).astype(np.float32), np.arange(8),
                    np.ones(8, np.int64))
    optimizer = m.make_optimizer(args, q_net.parameters())
    return q_net, target_net, optimizer, batch, args


def flat_weights(q_net):
    return torch.cat([p.detach().flatten() for p in q_net.parameters()]).numpy()


def learn_outcome(learn, m, **changes):
    """Two learning steps on the same batch: their stats and the weights after them."""
    q_net, target_net, optimizer, batch, args = learn_setting(m, **changes)
    stats = [learn(q_net, target_net, optimizer, batch, args, torch.device("cpu"))
             for _ in range(2)]
    return stats, flat_weights(q_net)


def check_10(m, reference):
    """learn: against the solution's learn on the same nets, batch and settings."""
    settings = [({}, "Double DQN, Huber"), ({"double": False}, "--no-double (eq. 3)"),
                ({"double": False, "double_bug": True}, "--double-bug"),
                ({"loss": "paper"}, "--loss paper"), ({"prioritized": True}, "--prioritized"),
                ({"max_grad_norm": 0.01}, "--max-grad-norm 0.01")]
    for changes, name in settings:
        (got_first, got_second), got_weights = learn_outcome(m.learn, m, **changes)
        (first, second), weights = learn_outcome(reference.learn, m, **changes)
        what = f"learn with {name}"
        if not np.allclose(as_numpy(got_first.td_errors), as_numpy(first.td_errors), atol=1e-5):
            if np.allclose(as_numpy(got_first.td_errors), -as_numpy(first.td_errors), atol=1e-5):
                raise AssertionError(f"{what}: the TD errors it returns have the opposite sign")
            raise AssertionError(f"{what}: the TD errors differ from the target this setting "
                                 f"asks for (check which target function it calls)")
        if not np.isclose(got_first.loss, first.loss, rtol=1e-5):
            reason = ("it ignores the importance weights of prioritized replay"
                      if changes.get("prioritized") else "check the loss --loss asks for")
            raise AssertionError(f"{what}: the loss {got_first.loss:.5f} is not the solution's "
                                 f"{first.loss:.5f}: {reason}")
        if np.allclose(got_weights, flat_weights(learn_setting(m, **changes)[0])):
            raise AssertionError(f"{what}: the weights did not change: it must take an "
                                 f"optimizer step")
        if not np.isclose(got_second.loss, second.loss, rtol=1e-4) or not np.allclose(
                got_weights, weights, atol=1e-5):
            raise AssertionError(f"{what}: a second step differs from the solution's: are the "
                                 f"gradients zeroed before each backward pass, and the gradient "
                                 f"norm clipped before the step?")
        if not np.isclose(got_first.mean_q, first.mean_q, rtol=1e-5):
            raise AssertionError(f"{what}: mean_q must be the mean of Q(s, .) over the batch")
