"""learn() uses the target the settings ask for, checked with hand-computed TD errors on two
tiny linear "networks" where the online argmax on s, the online argmax on s' and the target
net's max all pick different actions (so the original project's bug, the argmax on s, and the
plain DQN target give other numbers than Double DQN)."""
import numpy as np
import pytest
import torch
import torch.nn as nn


class LinearQ(nn.Module):
    """Q(s, a) = w_a * brightness(s) + b_a, brightness = mean pixel / 255 (0 black, 1 white)."""

    def __init__(self, w, b):
        super().__init__()
        self.w, self.b = nn.Parameter(torch.tensor(w)), nn.Parameter(torch.tensor(b))

    def forward(self, states):
        brightness = states.float().mean(dim=(1, 2, 3)) / 255.0
        return brightness[:, None] * self.w + self.b


BLACK, WHITE = np.zeros((1, 1, 1), np.uint8), np.full((1, 1, 1), 255, np.uint8)
# online: black -> (0, 1, 0.4) picks 1, white -> (1, 0, 0.4) picks 0
# target: white -> (1, 2, 3): evaluates action 0 as 1, action 1 as 2, its max is 3
ONLINE, TARGET = ([1.0, -1.0, 0.0], [0.0, 1.0, 0.4]), ([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
# transition 0: black -a=2-> white, r 0.5, Q(s, a) = 0.4; gamma 0.9:
#   Double DQN y = 0.5 + 0.9 * Q^(white, argmax Q(white) = 0) = 1.4     -> delta 1.0
#   bug        y = 0.5 + 0.9 * Q^(white, argmax Q(black) = 1) = 2.3     -> delta 1.9
#   DQN        y = 0.5 + 0.9 * max Q^(white)                  = 3.2     -> delta 2.8
# transition 1: white -a=0-> black, r -1, terminated: y = -1, Q(s, a) = 1 -> delta -2 always
EXPECTED = {"double": [1.0, -2.0], "double_bug": [1.9, -2.0], "dqn": [2.8, -2.0]}
WHAT = {"double": "eq. (4): the ONLINE net picks the action on s', the target net evaluates it",
        "double_bug": "the original's bug (original_game.md B7): the online argmax on s",
        "dqn": "eq. (3): max over the target net on s'"}


@pytest.mark.parametrize("setting", ["double", "double_bug", "dqn"])
def test_learn_uses_the_chosen_target(dqn, setting):
    q_net, target_net = LinearQ(*ONLINE), LinearQ(*TARGET)
    batch = dqn.Batch(np.stack([BLACK, WHITE]), np.array([2, 0]), np.array([0.5, -1.0], np.float32),
                      np.stack([WHITE, BLACK]), np.array([0.0, 1.0], np.float32),
                      np.ones(2, np.float32), np.arange(2), np.ones(2, np.int64))
    args = dqn.Args(gamma=0.9, double=setting == "double", double_bug=setting == "double_bug",
                    optimizer="adam", batch_size=2)
    optimizer = dqn.make_optimizer(args, q_net.parameters())
    stats = dqn.learn(q_net, target_net, optimizer, batch, args, torch.device("cpu"))
    assert stats.td_errors == pytest.approx(EXPECTED[setting], abs=1e-6), (
        f"learn with {setting}: TD errors y - Q(s, a) should be {EXPECTED[setting]}, "
        f"with y from {WHAT[setting]}")
