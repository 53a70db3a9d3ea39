"""The graders of the thirteen exercises (exercises/README.md). Each check_N(m) tries module m's
function on inputs whose answer is known and, where the result is wrong, says which classic
mistake it matches, without giving away the formula; every message shows the inputs.
tests/test_exercises.py runs them on the module under test; tests/test_exercise_kit.py shows
each diagnosis on a planted mistake."""
import copy
import dataclasses

import numpy as np
import torch


def close(a, b, tol=1e-5):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and np.allclose(a, b, atol=tol, rtol=tol)


def as_numpy(value):
    return value.detach().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)


def shown(value):
    """A number or an array as a student would write it: 0.5, [1, 0], [[1, 2], [3, 4]]."""
    value = as_numpy(value)
    if value.ndim == 0:
        return f"{float(value):.4g}"
    return "[" + ", ".join(shown(part) for part in value) + "]"


def call(function, **inputs):
    """`function(name value, ...)`: what a grader tried, inputs included."""
    return f"{function}({', '.join(f'{name} {shown(value)}' for name, value in inputs.items())})"


def grade(got, expected, mistakes, what):
    """Fail with the diagnosis of the first mistake `got` matches, or a general message; `what`
    names the call and its inputs (call())."""
    got = as_numpy(got)
    if close(got, expected):
        return
    for wrong, diagnosis in mistakes:
        if close(got, wrong):
            raise AssertionError(f"{what}: {diagnosis}")
    raise AssertionError(f"{what}: got {shown(np.round(got, 4))} on this hand-computed example, "
                         f"expected {shown(np.round(np.asarray(expected), 4))}")


T = torch.tensor


def check_1(m):
    """q_learning_target, eqs. (2)/(3)."""
    inputs = {"rewards": T([1.0, 0.0, -1.0]), "terminated": T([0.0, 1.0, 0.0]), "gamma": 0.9,
              "next_q_target": T([[1.0, 2.0], [3.0, 4.0], [5.0, -6.0]])}
    grade(m.q_learning_target(**inputs), [2.8, 0.0, 3.5], [
        ([2.8, 3.6, 3.5], "a transition that ended its episode (terminated = 1) still "
                          "bootstraps from Q^(s'): its target must be its reward alone"),
        ([1.9, 0.0, -0.1], "your target takes the mean over actions; eq. (3) takes the best "
                           "next action's value"),
        ([1.9, 0.0, -6.4], "your target takes the worst next action's value, not the best"),
        ([3.0, 0.0, 4.0], "your target ignores the discount gamma"),
    ], call("q_learning_target", **inputs))
    cut = {"rewards": T([1.0]), "terminated": T([0.0]), "gamma": 0.5,
           "next_q_target": T([[4.0, 2.0]])}
    grade(m.q_learning_target(**cut), [3.0], [],
          call("q_learning_target", **cut) + " (a step cut off by a time limit)")


def check_2(m):
    """UniformReplay._frame_numbers: states at episode starts repeat the first frame. Only
    frames that can end a sampled transition are asked (never an episode's first frame: _valid
    rejects those), so a walk that also stops at k itself is right too."""
    replay = m.UniformReplay(20, (1, 1, 1), history=3, seed=0)
    for k in range(12):
        replay.add(np.full((1, 1, 1), k, np.uint8), 0, 0.0, False, episode_start=k in (0, 5))
    k = np.array([6, 8, 2, 1, 11])
    expected = [[6, 5, 5, 5], [8, 7, 6, 5], [2, 1, 0, 0], [1, 0, 0, 0], [11, 10, 9, 8]]
    crossing = [[6, 5, 4, 3], [8, 7, 6, 5], [2, 1, 0, -1], [1, 0, -1, -2], [11, 10, 9, 8]]
    grade(replay._frame_numbers(k), expected, [
        (crossing, "your walk back crosses episode starts: at an episode's first frame the "
                   "state must repeat that frame, not reach into the episode before"),
        (np.asarray(expected)[:, ::-1], "your columns are oldest first; column 0 must be s' "
                                        "'s newest frame, k itself"),
    ], call("UniformReplay._frame_numbers", k=k) + " with history 3, frames 0-11 stored, "
       "episodes starting at frames 0 and 5")


def check_3(m):
    """double_dqn_target, eq. (4)."""
    inputs = {"rewards": T([0.0, 1.0, 2.0]), "terminated": T([0.0, 0.0, 1.0]), "gamma": 1.0,
              "next_q_online": T([[1.0, 5.0], [3.0, 0.0], [0.0, 9.0]]),
              "next_q_target": T([[10.0, 2.0], [4.0, 8.0], [7.0, 7.0]])}
    grade(m.double_dqn_target(**inputs), [2.0, 5.0, 2.0], [
        ([10.0, 9.0, 2.0], "your target equals eq. (3): the target net chose the next action. "
                           "In eq. (4) the net that chooses is not the net that values"),
        ([5.0, 4.0, 2.0], "your target values the next action with the online net; in eq. (4) "
                          "one net chooses and the other one values"),
        ([2.0, 5.0, 9.0], "a transition that ended its episode (terminated = 1) still "
                          "bootstraps: its target must be its reward alone"),
        ([1.0, 1.0, 2.0], "your target picks the action with the target net and values it with "
                          "the online net: the roles are swapped"),
    ], call("double_dqn_target", **inputs))
    ties = {"rewards": T([0.0]), "terminated": T([0.0]), "gamma": 1.0,
            "next_q_online": T([[2.0, 2.0]]), "next_q_target": T([[1.0, 3.0]])}
    grade(m.double_dqn_target(**ties), [1.0], [
        ([3.0], "on a tie of the online values the lowest action index must be chosen "
                "(torch.argmax does)")], call("double_dqn_target", **ties) + " (a tie)")


def check_4(m):
    """td_errors, eq. (6)."""
    inputs = {"targets": T([1.0, -2.0, 0.5, 4.0]), "q_taken": T([3.0, -1.0, 0.5, 1.0])}
    grade(m.td_errors(**inputs), [-2.0, -1.0, 0.0, 3.0], [
        ([2.0, 1.0, 0.0, -3.0], "your TD error has the opposite sign: eq. (6) measures how far "
                                "the target lies above the prediction"),
        ([2.0, 1.0, 0.0, 3.0], "your TD error is an absolute value; eq. (6) keeps its sign "
                               "(prioritized replay takes |delta| itself)"),
    ], call("td_errors", **inputs))


def losses_at(loss, xs, weights=None):
    return [float(loss(T([x]), None if weights is None else T([w]))) for x, w in
            zip(xs, weights or [None] * len(xs))]


XS = [0.0, 0.5, -0.5, 1.0, 2.0, -3.0]


def check_loss(loss, name, expected, mistakes):
    """A loss of single samples XS against known answers, then of a batch: mean and weights."""
    grade(losses_at(loss, XS), expected, mistakes, f"{name} of one sample x in {shown(XS)}")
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
        (np.sum(values), "average over the batch, do not sum")], call(name, delta=x))
    weights = T([2.0, 0.0])
    grade(float(loss(x, weights)), values[0], [
        (np.mean(values), "your loss ignores the importance weights")],
        call(name, delta=x, weights=weights))


def check_7(m):
    """importance_weights of rank-based prioritized replay."""
    ranks, alpha, beta = np.array([1, 2, 4, 7]), 0.7, 0.5
    got = m.importance_weights(ranks, alpha, beta)
    expected = (ranks / 7.0) ** (alpha * beta)
    p = ranks ** -alpha / np.sum(ranks ** -alpha)  # P(i) over the batch, as a student may write
    inverted = "rank 1, the most often replayed transition, must get the smallest weight"
    what = call("importance_weights", ranks=ranks, alpha=alpha, beta=beta)
    grade(got, expected, [
        (1 / expected, f"{inverted}; yours gets the largest"),
        ((1 / ranks) ** 0.35, f"{inverted}; yours gets the largest"),
        ((len(ranks) * p) ** -beta, "your weights are (N P(i))^-beta as written, without the "
                                    "division by max_j w_j: the largest weight of a batch must "
                                    "be exactly 1"),
        (ranks ** 0.35, "the largest weight of a batch must be exactly 1 (normalise by it)"),
        ((ranks / 7.0) ** 0.5, "your weights ignore alpha"),
        ((ranks / 7.0) ** 0.7, "your weights ignore beta"),
    ], what)
    assert np.asarray(got).dtype == np.float32, (
        f"{what}: importance_weights must return float32 (the batch's dtype)")
    assert float(np.max(m.importance_weights(np.array([3, 5]), 0.7, 1.0))) == 1.0, (
        "importance_weights(ranks [3, 5], alpha 0.7, beta 1): the largest weight of a batch "
        "must be exactly 1")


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
    steps = (0, 50, 100, 150, 300)
    what = "linear_epsilon(step 0, 50, 100, 150, 300; start 1, end 0.1, decay_steps 100)"
    got = [m.linear_epsilon(step, 1.0, 0.1, 100) for step in steps]
    grade(got, [1.0, 0.55, 0.1, 0.1, 0.1], [
        ([1.0, 0.55, 0.1, -0.35, -1.7], "your epsilon keeps falling after decay_steps and turns "
                                        "negative (the original project's bug): it must stay "
                                        "at end"),
        ([1.0, 0.55, 0.1, 0.0, 0.0], "your epsilon falls past end after decay_steps and stops "
                                     "at 0 (a clamp at 0): it must stop at end and stay there"),
        ([0.1, 0.55, 1.0, 1.0, 1.0], "your epsilon rises; it falls from start to end"),
        ([1.0, 0.5, 0.0, 0.0, 0.0], "your epsilon ends at 0, not at end"),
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
    """Two learning steps on the same batch: their stats, the online net's weights after them,
    and whether the target net is still the one learn was given."""
    q_net, target_net, optimizer, batch, args = learn_setting(m, **changes)
    target_before = flat_weights(target_net)
    stats = [learn(q_net, target_net, optimizer, batch, args, torch.device("cpu"))
             for _ in range(2)]
    return stats, flat_weights(q_net), np.array_equal(flat_weights(target_net), target_before)


def check_10(m, reference):
    """learn: against the solution's learn on the same nets, batch and settings."""
    settings = [({}, "Double DQN, Huber"), ({"double": False}, "--no-double (eq. 3)"),
                ({"double": False, "double_bug": True}, "--double-bug"),
                ({"loss": "paper"}, "--loss paper"), ({"prioritized": True}, "--prioritized"),
                ({"max_grad_norm": 0.01}, "--max-grad-norm 0.01")]
    for changes, name in settings:
        (got_first, got_second), got_weights, target_kept = learn_outcome(m.learn, m, **changes)
        (first, second), weights, _ = learn_outcome(reference.learn, m, **changes)
        what = f"learn with {name}"
        if not target_kept:
            raise AssertionError(f"{what}: it changed the target net; learn must leave Q^ alone "
                                 f"(the training loop copies the online net into it every C "
                                 f"updates, --target-period, not on every step)")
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
    for bad in ("nan", "inf"):
        check_learn_stops_on(m, float(bad))


def check_learn_stops_on(m, bad_reward):
    """A batch whose loss is not finite: learn must raise FloatingPointError before the step,
    so that a run stops with exit code 1 and keeps its last good weights."""
    q_net, target_net, optimizer, batch, args = learn_setting(m)
    rewards = batch.rewards.copy()
    rewards[0] = bad_reward
    before = flat_weights(q_net)
    what = f"learn on a batch with the reward {bad_reward} (its loss is {bad_reward})"
    try:
        m.learn(q_net, target_net, optimizer, batch._replace(rewards=rewards), args,
                torch.device("cpu"))
    except FloatingPointError:
        if not np.array_equal(flat_weights(q_net), before, equal_nan=True):
            raise AssertionError(f"{what}: it raised FloatingPointError after changing the "
                                 f"weights; stop before the optimizer's step") from None
        return
    except Exception as error:
        raise AssertionError(f"{what}: it raised {type(error).__name__}; a loss that is not "
                             f"finite must raise FloatingPointError (the run stops on it with "
                             f"exit code 1)") from None
    raise AssertionError(f"{what}: it took the step anyway (a nan loss writes nan into the "
                         f"weights); when the loss is not finite, raise FloatingPointError "
                         f"before the step: the run then stops with exit code 1 and keeps its "
                         f"last good weights")


def check_11(m):
    """n_step_returns, eq. (10): five windows of n = 3 steps, each with the rewards 1, 2, 3."""
    inputs = {"rewards": np.array([[1.0, 2.0, 3.0]] * 5, np.float32),
              "terminated": np.array([[0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 1], [0, 0, 1]],
                                     np.float32),
              "last": np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0]], bool),
              "gamma": 0.5}
    what = (call("n_step_returns", **inputs) + " (row 1: a crash at step 2; row 2: a time "
            "limit at step 1; row 3: the episode's last step is step 2, a crash follows in the "
            "next episode)")
    got = m.n_step_returns(**{k: v.copy() if k != "gamma" else v for k, v in inputs.items()})
    if not isinstance(got, tuple) or len(got) != 3:
        raise AssertionError(f"{what}: must return the three arrays (returns, terminated, m); "
                             f"learn discounts the bootstrap by gamma^m")
    returns, terminated, steps = (as_numpy(x) for x in got)
    grade(returns, [2.75, 2.0, 1.0, 2.0, 2.75], [
        ([2.75, 2.75, 1.0, 2.0, 2.75], "the returns: your sum runs on past a crash (row 1): "
                                       "nothing after a crash belongs to this episode"),
        ([2.75, 2.0, 2.75, 2.75, 2.75], "the returns: your sum runs on past `last` (rows 2 and "
                                        "3): at a time limit the sum stops and bootstraps"),
        ([2.75] * 5, "the returns: your sum never stops before n steps; it must stop at a "
                     "crash and at `last`"),
        ([1.375, 1.0, 0.5, 1.0, 1.375], "the returns: your discount powers are one too high; "
                                        "the first reward r_t counts in full (gamma^0)"),
    ], what)
    grade(terminated, [0, 1, 0, 0, 1], [
        ([0, 0, 0, 0, 0], "terminated: a crash inside the window must end it with terminated = 1 "
                          "(no bootstrap after a crash)"),
        ([0, 0, 0, 1, 1], "terminated: yours is the flag of the window's last step; it must be "
                          "the flag of the step the sum stopped at (row 1 crashes at step 2)"),
        ([0, 1, 0, 1, 1], "terminated: row 3's crash comes after its episode ended at `last`: "
                          "it belongs to the next episode"),
    ], what)
    grade(steps, [3, 2, 1, 2, 3], [
        ([2, 1, 0, 1, 2], "m: yours is one too low; m counts the rewards summed, and the "
                          "bootstrap state is the one reached after them (discount gamma^m)"),
        ([3, 3, 3, 3, 3], "m: yours is always n; it is the number of rewards summed, fewer where "
                          "a crash or `last` stops the window (learn discounts by gamma^m)"),
    ], what + ", m")
    for name, array in (("returns", returns), ("terminated", terminated)):
        assert array.dtype == np.float32, f"{what}: {name} must be float32 (the batch's dtype)"


def check_12(m):
    """large_margin_loss, eq. (12), per sample, with its gradient."""
    q = T([[1.0, 2.0, 3.0], [1.0, 2.0, 2.5], [5.0, 0.0, 0.0], [0.0, 4.0, 1.0]],
          requires_grad=True)
    demo_actions, margin = torch.tensor([2, 2, 0, 0]), 0.8
    what = call("large_margin_loss", q=q, demo_actions=demo_actions, margin=margin)
    loss = m.large_margin_loss(q, demo_actions, margin)
    if isinstance(loss, torch.Tensor) and loss.ndim == 0:
        raise AssertionError(f"{what}: eq. (12) is a loss per sample: return (B,), not the "
                             f"batch's mean or sum")
    grade(loss, [0.0, 0.3, 0.0, 4.8], [
        ([0.8, 0.8, 0.8, 4.8], "your margin is added to a_E too; l(a_E, a_E) = 0: only the other "
                               "actions must beat Q(s, a_E) by the margin"),
        ([0.8, 0.8, 0.8, 4.0], "your margin is added to a_E only; it belongs to every other "
                               "action"),
        ([-1.2, -0.7, -4.2, 0.0], "your loss takes the min over actions; eq. (12) takes the "
                                  "max, the action that comes closest to beating a_E"),
        ([0.0, -0.3, 0.0, -4.8], "your loss has the opposite sign: it must be >= 0, and 0 only "
                                 "where a_E leads every other action by the margin"),
        ([3.0, 2.8, 5.0, 4.8], "your loss does not subtract Q(s, a_E): it must be 0 where a_E "
                               "leads by the margin"),
    ], what)
    if not isinstance(loss, torch.Tensor) or not loss.requires_grad:
        raise AssertionError(f"{what}: the loss must keep its gradient (no .detach(), .item() "
                             f"or numpy): the optimizer learns from it")
    loss.sum().backward()
    grade(q.grad, [[0, 0, 0], [0, 1, -1], [0, 0, 0], [-1, 1, 0]], [],
          f"{what}, the gradient of the summed loss with respect to q")


def check_13(m):
    """late_learning_rate, eq. (13): constant to decay_start, then a line to 0 at total_steps."""
    steps = (0, 100, 150, 200, 300)
    what = ("late_learning_rate(step 0, 100, 150, 200, 300; lr 0.5, decay_start 100, "
            "total_steps 300)")
    got = [m.late_learning_rate(step, 0.5, 100, 300) for step in steps]
    grade(got, [0.5, 0.5, 0.375, 0.25, 0.0], [
        ([0.5, 1 / 3, 0.25, 1 / 6, 0.0], "your rate falls from step 0; it stays at lr until "
                                         "decay_start"),
        ([0.5, 0.5, 5 / 12, 1 / 3, 1 / 6], "your rate reaches 0 total_steps after decay_start; "
                                           "it must reach 0 at total_steps, the run's last step"),
        ([0.5, 0.5, 0.125, 0.25, 0.5], "your rate rises back to lr; it falls from lr to 0"),
    ], what)
    what = "late_learning_rate(step 200; lr 0.5, decay_start 0, total_steps 300)"
    grade(m.late_learning_rate(200, 0.5, 0, 300), 0.5, [
        (1 / 6, "decay_start 0 means the rate never falls (the runs before the option), not "
                "that it falls from step 0"),
    ], what)
