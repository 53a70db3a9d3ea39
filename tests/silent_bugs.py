"""The original project's silent bugs (original_game.md B16), switched back on for the lab of tutorial.md
section 14. Each entry of BUGS patches a loaded trainer module in place; the same entries serve
`pytest --bug NAME` (tests/conftest.py: which tests catch it) and tools/silent_bug_lab.py (a
training run with the bug: how learning changes).

    pytest tests/test_dqn_math.py --bug paper-loss
    python tools/silent_bug_lab.py --bug paper-loss -- --total-steps 30000 --run-name lab_paper_loss
"""
import dataclasses


def double_dqn_on_s(module):
    """original_game.md B7: the Double-DQN target takes the online argmax on s instead of s'. `learn` runs
    with the trainer's own --double-bug path (buggy_double_dqn_target) in place of eq. (4)."""
    learn = module.learn

    def learn_with_target_on_s(q_net, target_net, optimizer, batch, args, device):
        if args.double:  # only where eq. (4) was asked for; plain DQN stays plain
            args = dataclasses.replace(args, double=False, double_bug=True)
        return learn(q_net, target_net, optimizer, batch, args, device)

    module.learn = learn_with_target_on_s


def paper_loss(module):
    """original_game.md B7: the "Huber" loss is the paper's min(|x|, x^2), which has no factor 1/2."""
    module.huber_loss = module.paper_loss


def unclamped_epsilon(module):
    """original_game.md B16.3: epsilon falls linearly forever (negative after the schedule is over twice)."""
    def linear_epsilon(step, start, end, decay_steps):
        return start + (end - start) * step / decay_steps

    module.linear_epsilon = linear_epsilon


def raw_pixels(module):
    """original_game.md B16.5: the network is fed the raw 0-255 pixel values (no division by 255)."""
    def forward(self, states):
        return self.head(self.features(states.permute(0, 3, 1, 2).float()))

    module.QNetwork.forward = forward


BUGS = {
    "double-dqn-on-s": double_dqn_on_s,
    "paper-loss": paper_loss,
    "unclamped-epsilon": unclamped_epsilon,
    "raw-pixels": raw_pixels,
}


def apply_bug(module, name):
    """Patch `module` (a loaded dqn_racer) with BUGS[name]; ValueError naming the choices."""
    if name not in BUGS:
        raise ValueError(f"unknown bug {name!r}; choose one of {', '.join(BUGS)}")
    BUGS[name](module)
    return module
