"""Known-answer tests for the maths of dqn_racer.py: targets (2)-(4), TD errors (6), the losses
(5), the schedules, the network's shapes and one learning step."""
import math

import numpy as np
import pytest
import torch

GAMMA = 0.9


def t(values):
    return torch.tensor(values, dtype=torch.float32)


def test_q_learning_target_known_values(dqn):
    rewards, terminated = t([1.0, 2.0, -1.0]), t([0.0, 1.0, 0.0])
    next_q = t([[0.5, 3.0], [10.0, 20.0], [-2.0, -4.0]])
    y = dqn.q_learning_target(rewards, terminated, GAMMA, next_q)
    assert torch.allclose(y, t([1.0 + 0.9 * 3.0, 2.0, -1.0 + 0.9 * -2.0])), (
        "q_learning_target must be r + gamma * max_a' Q^(s', a') and exactly r when terminated")


def test_truncated_transition_bootstraps(dqn):
    # A time-limit cut is NOT terminal: terminated = 0 although the episode is "done".
    y = dqn.q_learning_target(t([0.5]), t([0.0]), GAMMA, t([[1.0, 2.0]]))
    assert y.item() == pytest.approx(0.5 + 0.9 * 2.0), (
        "a truncated (not terminated) transition must still bootstrap from Q^(s')")


def test_double_dqn_target_selects_online_evaluates_target(dqn):
    rewards, terminated = t([1.0, 1.0]), t([0.0, 1.0])
    next_q_online = t([[0.0, 5.0, 1.0], [9.0, 0.0, 0.0]])   # online argmax: 1, 0
    next_q_target = t([[7.0, 2.0, 3.0], [4.0, 8.0, 8.0]])   # target max would be 7 / 8
    y = dqn.double_dqn_target(rewards, terminated, GAMMA, next_q_online, next_q_target)
    assert torch.allclose(y, t([1.0 + 0.9 * 2.0, 1.0])), (
        "double_dqn_target must pick the action with the ONLINE net on s' and evaluate it with "
        "the TARGET net (eq. 4); a terminated transition's target is r")


def test_double_dqn_target_ties_pick_lowest_action(dqn):
    y = dqn.double_dqn_target(t([0.0]), t([0.0]), GAMMA, t([[2.0, 2.0, 1.0]]), t([[1.0, 3.0, 5.0]]))
    assert y.item() == pytest.approx(0.9 * 1.0), (
        "with a tie in the online Q(s') the first (lowest-index) action is selected")


def test_the_original_double_dqn_bug_differs_on_designed_example(dqn):
    """The original's bug (original_game.md B7) is eq. (4) given the online Q on s, not s'."""
    rewards, terminated = t([0.0]), t([0.0])
    q_online_s = t([[9.0, 0.0]])        # on s the online net prefers action 0 ...
    next_q_online = t([[0.0, 9.0]])     # ... on s' it prefers action 1
    next_q_target = t([[1.0, 5.0]])
    correct = dqn.double_dqn_target(rewards, terminated, GAMMA, next_q_online, next_q_target)
    buggy = dqn.double_dqn_target(rewards, terminated, GAMMA, q_online_s, next_q_target)
    assert correct.item() == pytest.approx(0.9 * 5.0), (
        "double_dqn_target: the online net picks action 1 on s', the target net values it 5.0")
    assert buggy.item() == pytest.approx(0.9 * 1.0), (
        "the original bug: argmax of the online Q on s, evaluated by the target net on s'")


def test_td_errors_sign(dqn):
    delta = dqn.td_errors(t([3.0, 0.0]), t([1.0, 2.0]))
    assert torch.equal(delta, t([2.0, -2.0])), "td_errors is y - Q(s, a) (eq. 6), not Q - y"


@pytest.mark.parametrize("x, huber, huber_grad, paper, paper_grad", [
    (0.5, 0.125, 0.5, 0.25, 1.0),
    (-0.5, 0.125, -0.5, 0.25, -1.0),
    (2.0, 1.5, 1.0, 2.0, 1.0),
    (-2.0, 1.5, -1.0, 2.0, -1.0),
])
def test_huber_and_paper_loss_values_and_gradients(dqn, x, huber, huber_grad, paper, paper_grad):
    for loss_fn, value, grad in ((dqn.huber_loss, huber, huber_grad),
                                 (dqn.paper_loss, paper, paper_grad)):
        delta = torch.tensor([x], requires_grad=True)
        loss = loss_fn(delta)
        loss.backward()
        assert loss.item() == pytest.approx(value), (
            f"{loss_fn.__name__}({x}) should be {value}: Huber = 0.5x^2 inside |x|<=1 and "
            f"|x|-0.5 outside; the paper's eq. (5) = min(|x|, x^2)")
        assert delta.grad.item() == pytest.approx(grad), (
            f"gradient of {loss_fn.__name__} at {x} should be {grad}")


def test_losses_at_one_and_the_paper_gradient_jump(dqn):
    assert dqn.huber_loss(t([1.0])).item() == pytest.approx(0.5), "Huber at 1 is 0.5 * 1^2"
    assert dqn.paper_loss(t([1.0])).item() == pytest.approx(1.0), "min(|1|, 1^2) = 1"
    grads = []
    for x in (1.0 - 1e-3, 1.0 + 1e-3):
        for loss_fn in (dqn.huber_loss, dqn.paper_loss):
            delta = torch.tensor([x], requires_grad=True)
            loss_fn(delta).backward()
            grads.append(delta.grad.item())
    huber_below, paper_below, huber_above, paper_above = grads
    assert huber_below == pytest.approx(1.0, abs=2e-3) and huber_above == pytest.approx(1.0), (
        "the true Huber gradient is continuous at |x| = 1")
    assert paper_below == pytest.approx(2.0, abs=3e-3) and paper_above == pytest.approx(1.0), (
        "the paper's loss min(|x|, x^2) has gradient ~2 just below |x| = 1 and 1 just above")


def test_losses_apply_importance_weights_and_average(dqn):
    delta, weights = t([0.5, 2.0]), t([1.0, 0.25])
    assert dqn.huber_loss(delta, weights).item() == pytest.approx((0.125 + 0.25 * 1.5) / 2), (
        "huber_loss must multiply each sample's loss by its weight, then average over the batch")
    assert dqn.paper_loss(delta, weights).item() == pytest.approx((0.25 + 0.25 * 2.0) / 2), (
        "paper_loss must multiply each sample's loss by its weight, then average over the batch")


def test_linear_epsilon_is_clamped(dqn):
    eps = [dqn.linear_epsilon(step, 1.0, 0.1, 500_000) for step in (0, 250_000, 500_000, 600_000,
                                                                  10_000_000)]
    assert eps[:3] == pytest.approx([1.0, 0.55, 0.1]), (
        "epsilon falls linearly: 1.0 at step 0, halfway (0.55) at 250k, 0.1 at 500k")
    assert eps[3] == pytest.approx(0.1) and eps[4] == pytest.approx(0.1), (
        "epsilon must stay at its final value after the schedule (the original went below 0)")


def test_training_start_positions(dqn):
    """random: a random segment every episode; line: the start line; mixed: alternate, first
    episode at the line."""
    assert [dqn.training_start_position("mixed", episode) for episode in range(4)] == [
        0.0, "random", 0.0, "random"]
    assert {dqn.training_start_position("random", episode) for episode in range(3)} == {"random"}
    assert {dqn.training_start_position("line", episode) for episode in range(3)} == {0.0}


def test_linear_beta(dqn):
    assert dqn.linear_beta(0, 0.5, 1000) == pytest.approx(0.5), "beta starts at beta0"
    assert dqn.linear_beta(500, 0.5, 1000) == pytest.approx(0.75), "beta rises linearly"
    assert dqn.linear_beta(1000, 0.5, 1000) == pytest.approx(1.0), "beta reaches 1 at the end"
    assert dqn.linear_beta(5000, 0.5, 1000) == pytest.approx(1.0), "beta must stop at 1"


@pytest.mark.parametrize("obs_mode, history, channels", [("rgb", 1, 3), ("gray", 4, 4),
                                                         ("rgb", 4, 12), ("gray", 1, 1)])
def test_network_shapes_and_parameter_count(dqn, obs_mode, history, channels):
    config = {"obs_mode": obs_mode, "history": history, "action_set": "3", "obs_size": 84}
    net = dqn.make_network(config, torch.device("cpu"))
    assert net.features[0].in_channels == channels, (
        f"obs_mode {obs_mode} with history {history} stacks {channels} input channels")
    states = torch.randint(0, 256, (2, 84, 84, channels), dtype=torch.uint8)
    assert net(states).shape == (2, 3), "one Q-value per action for every state"
    n_params = sum(p.numel() for p in net.parameters())
    assert n_params == 1_683_619 - 6_176 + (32 * channels * 64 + 32), (
        "Figure 1: conv 8x8/4 x32, 4x4/2 x64, 3x3/1 x64, fc 512, 3 outputs (original_game.md B6: 1,683,619 "
        "parameters with 3 input channels)")


def test_network_scales_uint8_inputs_to_unit_range(dqn):
    torch.manual_seed(0)
    net = dqn.QNetwork(1, 2, 36)
    white = torch.full((1, 36, 36, 1), 255, dtype=torch.uint8)
    expected = net.head(net.features(torch.ones(1, 1, 36, 36)))
    assert torch.allclose(net(white), expected), "the network must divide uint8 pixels by 255"


def test_polyak_update_known_values(dqn):
    """Target weights 0, online weights 1: after one update with tau 0.25 every target weight is
    0.25, after two 1 - 0.75**2 = 0.4375; the online net is untouched."""
    online, target = dqn.QNetwork(1, 2, 36), dqn.QNetwork(1, 2, 36)
    with torch.no_grad():
        for p_online, p_target in zip(online.parameters(), target.parameters()):
            p_online.fill_(1.0)
            p_target.fill_(0.0)
    dqn.polyak_update(target, online, 0.25)
    assert all(torch.all(p == 0.25) for p in target.parameters())
    dqn.polyak_update(target, online, 0.25)
    assert all(torch.allclose(p, torch.tensor(0.4375)) for p in target.parameters())
    assert all(torch.all(p == 1.0) for p in online.parameters())


def test_adam_takes_its_epsilon_from_the_settings(dqn):
    args = dqn.Args(optimizer="adam", adam_eps=1.5e-4)
    optimizer = dqn.make_optimizer(args, dqn.QNetwork(1, 2, 36).parameters())
    assert optimizer.param_groups[0]["eps"] == 1.5e-4


def test_learn_step_moves_q_toward_target(dqn):
    """One RMSProp step on a batch whose target is known lowers the TD error."""
    torch.manual_seed(0)
    args = dqn.Args(optimizer="adam", learning_rate=1e-3, batch_size=4)
    net = dqn.QNetwork(1, 2, 36)
    target = dqn.QNetwork(1, 2, 36)
    target.load_state_dict(net.state_dict())
    optimizer = dqn.make_optimizer(args, net.parameters())
    g = torch.Generator().manual_seed(1)
    states = torch.randint(0, 256, (4, 36, 36, 1), dtype=torch.uint8, generator=g).numpy()
    batch = dqn.Batch(states, torch.tensor([0, 1, 0, 1]).numpy(), t([1.0] * 4).numpy(), states,
                      t([1.0] * 4).numpy(), t([1.0] * 4).numpy(), torch.arange(4).numpy(),
                      np.ones(4, np.int64))
    first = dqn.learn(net, target, optimizer, batch, args, torch.device("cpu"))
    for _ in range(20):
        last = dqn.learn(net, target, optimizer, batch, args, torch.device("cpu"))
    with torch.no_grad():
        q = net(torch.from_numpy(states)).gather(1, torch.tensor([[0], [1], [0], [1]]))
    assert first.td_errors.shape == (4,), "learn returns one TD error per sample"
    assert abs(last.td_errors).mean() < 0.5 * abs(first.td_errors).mean(), (
        "repeated updates on terminal transitions with reward 1 must move Q(s, a) toward 1")
    assert torch.allclose(q, torch.ones_like(q), atol=0.3), (
        "after 21 updates Q(s, a) of these terminal transitions must be close to their reward 1")
    assert math.isfinite(last.loss) and math.isfinite(last.mean_q), "loss and mean Q are finite"
