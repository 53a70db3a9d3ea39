"""DQN Racer: a Deep Q-Network learns to drive a pseudo-3D racing car from pixels.

In the order of the Methods of Yu, Palefsky-Smith, Bedi (CS231n): settings, the Nature CNN, the
replay, targets and losses (eqs. 1-6), prioritized replay, the learning step, the loop, greedy
evaluation; search "(4)" for eq. (4). The plumbing (files, logs, resume) is trainer_plumbing.py.

    python dqn_racer.py                                   # train with the default settings
    python dqn_racer.py --help                            # every option of the paper is a flag
    python dqn_racer.py --preset paper                    # the paper's own settings
    python dqn_racer.py --resume runs/NAME                # continue a stopped run exactly
    python dqn_racer.py --eval runs/NAME/best.pt --episodes 10 --seed 3 --json summary.json
"""
import collections
import copy
import dataclasses
import functools
import sys
from dataclasses import dataclass, field
from typing import NamedTuple

import trainer_plumbing as plumbing  # first: a Ctrl-C while torch loads is one line, exit 130
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


def arg(default, help, choices=None, above=None, minimum=None, maximum=None):
    """A dataclass field with its command-line help and allowed values (checked by validate)."""
    bounds = {"choices": choices, "above": above, "minimum": minimum, "maximum": maximum}
    return field(default=default, metadata={"help": help, **bounds})


@dataclass
class Args:
    """All settings of a run. Defaults: the paper's best configuration (R2, 3 actions, RGB,
    history 1, lr 1e-4) with Double DQN and the true Huber loss on Racer-v0, and a few measured
    changes for 150,000 steps on a CPU; `--preset paper` sets the paper's values. tutorial.md
    section 11 lists each difference with its evidence (runs in results/README.md)."""

    # the run
    run_name: str = arg("", "folder runs/<name> of the run; empty: racer_s<seed>_<time>")
    runs_dir: str = arg("runs", "folder that holds the runs")
    resume: str = arg("", "continue the stopped run in this folder (runs/<name>) exactly")
    preset: str = arg("", "paper: set every value the paper states; later flags override it",
                      ["", "paper"])
    bug: str = arg("", "the bug lab: switch on one of the original project's silent bugs, or a "
                   "mystery one", ["", "mystery", *plumbing.SILENT_BUGS])
    mystery_seed: int = arg(0, "which bug --bug mystery switches on", minimum=0)
    total_steps: int = arg(150_000, "agent steps to train for (one step = 4 frames)", above=0)
    seed: int = arg(1, "seed of the agent, the network and the env (same seed: same run)",
                    minimum=0)
    checkpoint_every: int = arg(25_000, "save weights and the resume file this often", above=0)
    tensorboard: bool = arg(False, "also log to TensorBoard (needs the tensorboard package)")
    device: str = arg("auto", "torch device: auto (cuda if available)", ["auto", "cpu", "cuda"])
    threads: int = arg(0, "torch CPU threads (0: one per core)", minimum=0)
    # the environment
    track: str = arg("v2", "track", ["v2", "v4", "easy", "straight", "random"])
    track_seed: int = arg(0, "layout of --track random (each seed gives another)", minimum=0)
    traffic: int = arg(0, "cars (RacerTraffic-v0: --track v4 --traffic 200 --sprites)", minimum=0,
                       maximum=10_000)  # the game has 200
    sprites: bool = arg(False, "roadside sprites (trees, billboards) that end an episode when hit")
    reward: str = arg("R2", "reward: R1 (eq. 8), R2 (eq. 9) or another of sim.rewards.REWARDS")
    action_set: str = arg("3", "actions: 3 (faster + left/right/straight) or 9 (every key)",
                          ["3", "9"])
    obs_mode: str = arg("rgb", "observation: rgb (3 channels) or gray (1)", ["rgb", "gray"])
    obs_size: int = arg(84, "observation width and height in pixels (the paper: 84)", minimum=36)
    history: int = arg(1, "frames stacked into one state (the paper: 4 gray, then 1 rgb)", [1, 4])
    train_start: str = arg("random", "training episodes start at a random segment, the line, or "
                           "mixed (every other at the line)", ["random", "line", "mixed"])
    x_bound: float = arg(1.0, "an episode ends when |x| exceeds this (road edges: +-1)", above=0)
    max_episode_steps: int = arg(5_000, "truncate episodes here (0: never); it bootstraps, (3)",
                                 minimum=0)
    # Q-learning, eqs. (1)-(6)
    gamma: float = arg(0.99, "discount factor gamma of eq. (1)", minimum=0, maximum=1)
    n_step: int = arg(3, "n rewards before the bootstrap, eq. (10) (1: (3), (4))", minimum=1,
                      maximum=100)
    augment: str = arg("none", "shift: random shifts of up to 4 pixels of s and s' in the update "
                       "(DrQ), never when acting", ["none", "shift"])
    dueling: bool = arg(False, "dueling head: Q = V + A - mean A, eq. (11) (Wang et al. 2016)")
    double: bool = arg(True, "Double DQN targets, eq. (4) (off: the DQN target, eq. (3))")
    double_bug: bool = arg(False, "the original's Double DQN bug: a* chosen on s, not s' (B7)")
    loss: str = arg("huber", "huber (delta 1) or paper: min(|x|, x^2) of (5)", ["huber", "paper"])
    prioritized: bool = arg(False, "rank-based prioritized replay, priorities |TD error| (6)")
    per_alpha: float = arg(0.7, "prioritized replay: the priority exponent", minimum=0, maximum=1)
    per_beta0: float = arg(0.5, "prioritized replay: beta, annealed to 1", minimum=0, maximum=1)
    per_sort_every: int = arg(100_000, "prioritized replay: re-sort the heap this often", above=0)
    # the training loop
    replay_size: int = arg(100_000, "replay capacity in transitions (a frame each)", above=0)
    batch_size: int = arg(32, "minibatch size", above=0)
    learning_starts: int = arg(5_000, "uniformly random steps that fill the replay", minimum=0)
    train_frequency: int = arg(4, "one gradient update every this many agent steps", above=0)
    target_period: int = arg(250, "copy the online net to the target net every C updates", above=0)
    target_tau: float = arg(0.0, "Polyak target: Q^ <- tau Q + (1-tau) Q^ every update instead "
                            "of copies (0: copies)", minimum=0, maximum=1)
    eps_start: float = arg(1.0, "exploration epsilon at step 0", minimum=0, maximum=1)
    eps_end: float = arg(0.01, "final exploration epsilon", minimum=0, maximum=1)
    eps_decay_steps: int = arg(25_000, "agent steps over which epsilon falls linearly", above=0)
    optimizer: str = arg("adam", "update rule", ["rmsprop", "adam", "adagrad"])
    learning_rate: float = arg(1e-4, "learning rate (the paper's best: 1e-4)", above=0)
    lr_decay_start: int = arg(50_000, "from this step the learning rate falls linearly to 0 at "
                              "--total-steps, eq. (13) (0 or past the end: never)", minimum=0)
    adam_eps: float = arg(1e-8, "Adam epsilon (torch's 1e-8; Rainbow's 1.5e-4)", above=0)
    rms_alpha: float = arg(0.95, "RMSProp squared-gradient decay", minimum=0, maximum=1)
    rms_momentum: float = arg(0.95, "RMSProp momentum", minimum=0, maximum=1)
    rms_eps: float = arg(0.1, "RMSProp epsilon, outside the sqrt (make_optimizer)", minimum=0)
    max_grad_norm: float = arg(0.0, "clip the gradient norm to this (0: no clipping)", minimum=0)
    eval_every: int = arg(10_000, "drive greedily this often; keep the best as best.pt", above=0)
    eval_seed: int = arg(100, "first seed of those evaluations (report on others)", minimum=0)
    # learning from demonstrations (DQfD, Hester et al. 2018), eq. (12)
    demos: str = arg("", "demonstrations: episodes files of sim.play or baselines.py --record, "
                     "separated by commas; kept in the replay for the whole run")
    demo_pretrain_steps: int = arg(0, "updates on the demonstrations before acting", minimum=0)
    demo_ratio: float = arg(0.25, "share of each minibatch drawn from the demonstrations",
                            minimum=0, maximum=1)
    demo_margin: float = arg(0.8, "margin l of the large-margin loss (12)", minimum=0)
    demo_weight: float = arg(1.0, "weight of the large-margin loss (12) beside TD's", minimum=0)
    # evaluation
    eval: str = arg("", "evaluate this checkpoint instead of training")
    episodes: int = arg(10, "evaluation episodes", above=0)
    eval_starts: str = arg("line", "evaluation starts at the line (the paper's test) or diverse: "
                           "anywhere on the lap, off centre, at speed", ["line", "diverse"])
    eval_laps: int = arg(2, "an evaluation episode ends at a crash or after these laps", above=0)
    random_start_steps: int = arg(10, "random actions before the agent drives (paper)", minimum=0)
    json: str = arg("", "evaluation: write the summary to this JSON file")
    gif: str = arg("", "evaluation: write the first episode with its Q-values as this GIF")
    gif_steps: int = arg(500, "evaluation: at most this many frames in the GIF", above=0)


# Figure 1: the Nature CNN (Mnih et al. 2015).
class QNetwork(nn.Module):
    """conv 8x8/4 x32 - conv 4x4/2 x64 - conv 3x3/1 x64 - fc 512 - one Q-value per action.

    Input: uint8 states (B, H, W, history*C), channels last like the env's frames, scaled to
    [0, 1] here (the original fed raw 0-255 values into weights of std 0.1, original_game.md
    B16.5); PyTorch's default initialisation. dueling: two fc 512 streams after the convolutions,
    a state value V(s) and advantages A(s, a), joined by eq. (11)."""

    def __init__(self, in_channels, n_actions, obs_size=84, dueling=False):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, 32, kernel_size=8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        side = ((obs_size - 8) // 4 + 1 - 4) // 2 + 1 - 2  # 84 -> 20 -> 9 -> 7

        def stream(outputs):
            return nn.Sequential(nn.Linear(64 * side * side, 512), nn.ReLU(),
                                 nn.Linear(512, outputs))

        self.head = stream(n_actions)  # the advantages A(s, .) when dueling
        self.value = stream(1) if dueling else None

    def forward(self, states):
        x = self.features(states.permute(0, 3, 1, 2).float() / 255.0)
        if self.value is None:
            return self.head(x)
        return dueling_q_values(self.value(x), self.head(x))


def dueling_q_values(value, advantages):
    """Eq. (11), the dueling head (Wang et al. 2016): Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a').
    With the mean subtracted, a constant added to every advantage cancels: V sets the level."""
    return value + advantages - advantages.mean(dim=1, keepdim=True)


def make_network(config, device):
    """The Q-network for a config dict with action_set, obs_mode, obs_size, history (dueling)."""
    channels = (3 if config["obs_mode"] == "rgb" else 1) * config["history"]
    return QNetwork(channels, int(config["action_set"]), config["obs_size"],
                    config.get("dueling", False)).to(device)


# Experience replay. Each frame is stored once, in a ring buffer; a transition is the frame in
# slot i (s'), the frame before it (s) and the action, reward and terminated flag stored with
# slot i. Slots flagged episode_start hold the first frame of an episode and no transition.
class Batch(NamedTuple):
    states: np.ndarray        # (B, H, W, history*C) uint8
    actions: np.ndarray       # (B,) int64
    rewards: np.ndarray       # (B,) float32: r, or the n-step return of eq. (10)
    next_states: np.ndarray   # (B, H, W, history*C) uint8: s', or the state n steps on
    terminated: np.ndarray    # (B,) float32, 1.0 where the episode ended at s'
    weights: np.ndarray       # (B,) float32 importance weights (all 1 for uniform replay)
    ids: np.ndarray           # (B,) int64 ring slots of the transitions
    steps: np.ndarray         # (B,) int64: m, the rewards summed in eq. (10) (1: s' is next)
    demonstration: np.ndarray = None  # (B,) bool: the teacher's transitions (None: no teacher)


def random_shift(states, pad, rng):
    """DrQ's augmentation (Kostrikov, Yarats, Fergus 2020): each state (B, H, W, C) moved by its
    own random shift of up to `pad` pixels in x and y, its border repeated into the gap (pad by
    `pad` with the edge, crop a random H x W window); the frames of a stacked state move as one."""
    batch, height, width, _ = states.shape
    padded = np.pad(states, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    top, left = rng.integers(0, 2 * pad + 1, size=(2, batch))
    shifted = np.empty_like(states)
    for i in range(batch):  # slices: a tenth of the time of one fancy index over the batch
        shifted[i] = padded[i, top[i]:top[i] + height, left[i]:left[i] + width]
    return shifted


TOO_FEW_TRANSITIONS = "the replay holds almost no complete transitions; raise --learning-starts"


class UniformReplay:
    """Ring buffer of frames; samples transitions (s, a, r, s', terminated) uniformly.

    States are rebuilt on sampling by stacking `history` frames, oldest first, along the channel
    axis. Frames before an episode's first frame are replaced by that first frame (as DQN does).
    A transition is only sampled while all the frames it needs are still stored: the oldest
    slots, whose earlier frames the write head has overwritten, are skipped."""

    def __init__(self, capacity, frame_shape, history, seed, n_step=1, gamma=0.99, shift=0):
        self.capacity, self.history = capacity, history
        self.n_step, self.gamma, self.shift = n_step, gamma, shift  # shift: random_shift's pad
        self.frames = np.zeros((capacity, *frame_shape), dtype=np.uint8)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.episode_start = np.zeros(capacity, dtype=bool)
        self.num_added = 0  # frames ever written; frame number k lives in slot k % capacity
        self.rng = np.random.default_rng(seed)

    def __len__(self):
        return min(self.num_added, self.capacity)

    def add(self, frame, action, reward, terminated, episode_start):
        """Store the frame reached by `action` (with episode_start: an episode's first frame)."""
        slot = self.num_added % self.capacity
        self.frames[slot] = frame
        self.actions[slot], self.rewards[slot] = action, reward
        self.terminated[slot], self.episode_start[slot] = terminated, episode_start
        self.num_added += 1
        return slot

    def _frame_numbers(self, k):
        """(B, history+1) frame numbers k, k-1, ... with the walk stopped at an episode start:
        column 0 is s' 's newest frame, column 1 s 's. _valid rejects walks below the oldest."""
        # Exercise 2: stacking frames at episode starts
        numbers = [k, k - 1]
        for _ in range(self.history - 1):
            newest = numbers[-1]
            at_start = self.episode_start[newest % self.capacity]
            numbers.append(np.where(at_start, newest, newest - 1))
        return np.stack(numbers, axis=1)

    def _valid(self, k):
        """Whether frame number k (an array) ends a transition whose frames are all stored."""
        oldest = max(0, self.num_added - self.capacity)
        stored = (k >= oldest) & (k < self.num_added)
        starts = self.episode_start[k % self.capacity]
        return stored & ~starts & (self._frame_numbers(k)[:, -1] >= oldest)

    def _stack(self, numbers):
        """(B, n) frame numbers, newest first -> (B, H, W, n*C) states, oldest frame first."""
        frames = self.frames[numbers[:, ::-1] % self.capacity]  # (B, n, H, W, C)
        batch, n, height, width, channels = frames.shape
        return frames.transpose(0, 2, 3, 1, 4).reshape(batch, height, width, n * channels)

    def _window(self, k):
        """Rewards, terminated flags and episode ends (B, n_step) of the steps whose frames are
        k, k+1, ..., k+n-1: a step is its episode's last where the next slot starts an episode
        or where nothing newer is stored yet (those after it are then cut off)."""
        numbers = k[:, None] + np.arange(self.n_step)
        newest = self.num_added - 1
        slots = np.minimum(numbers, newest) % self.capacity
        last = (numbers >= newest) | self.episode_start[(numbers + 1) % self.capacity]
        return self.rewards[slots], self.terminated[slots], last

    def _batch(self, slots, weights):
        k = self.num_added - 1 - (self.num_added - 1 - slots) % self.capacity  # slot -> number
        returns, terminated, steps = n_step_returns(*self._window(k), self.gamma)
        states = self._stack(self._frame_numbers(k)[:, 1:])
        next_states = self._stack(self._frame_numbers(k + steps - 1)[:, :-1])
        if self.shift:
            states, next_states = (random_shift(x, self.shift, self.rng)
                                   for x in (states, next_states))
        return Batch(states, self.actions[slots], returns, next_states, terminated, weights,
                     slots, steps)

    def sample(self, batch_size, beta=None):
        """batch_size transitions drawn uniformly with replacement (beta is unused here)."""
        oldest = max(0, self.num_added - self.capacity)
        k = self.rng.integers(oldest, self.num_added, size=batch_size)
        for _ in range(1000):
            bad = ~self._valid(k)
            if not bad.any():
                return self._batch(k % self.capacity, np.ones(batch_size, dtype=np.float32))
            k[bad] = self.rng.integers(oldest, self.num_added, size=int(bad.sum()))
        raise RuntimeError(TOO_FEW_TRANSITIONS)

    def update_priorities(self, ids, priorities):
        """Uniform replay has no priorities."""


class FrameStack:
    """The agent's state: the last `history` frames, the first repeated at a reset (as replay)."""

    def __init__(self, history):
        self.frames = collections.deque(maxlen=history)

    def reset(self, frame):
        self.frames.extend([frame] * self.frames.maxlen)

    def push(self, frame):
        self.frames.append(frame)

    def state(self):
        return np.concatenate(self.frames, axis=-1)


# Q-learning: eqs. (1)-(3) with the target network Q^, Double DQN (4), the loss (5), the TD
# error (6), on batched tensors. `terminated` is 1.0 where the episode really ended (a crash);
# a time limit (truncated) is NOT terminal: s' still has a value. Hence (1 - terminated).
# gamma is a number, or per sample gamma^m after the m rewards of the n-step returns (10).
def q_learning_target(rewards, terminated, gamma, next_q_target):
    """DQN target of eqs. (2)/(3): y = r + gamma (1 - terminated) max_a' Q^(s', a'), with
    next_q_target (B, A) the target net's Q^(s', .). Eq. (1) uses the online net instead."""
    # Exercise 1 (eq. 3): the DQN target
    return rewards + gamma * (1.0 - terminated) * next_q_target.max(dim=1).values


def double_dqn_target(rewards, terminated, gamma, next_q_online, next_q_target):
    """Double DQN target of eq. (4): y = r + gamma (1 - terminated) Q^(s', argmax_a Q(s', a)).
    The ONLINE net selects the action on s' (next_q_online), the TARGET net evaluates it
    (next_q_target): separating them reduces max's overestimation. Ties: the lowest index."""
    # Exercise 3 (eq. 4): the Double DQN target
    best_next_action = next_q_online.argmax(dim=1, keepdim=True)
    next_value = next_q_target.gather(1, best_next_action).squeeze(1)
    return rewards + gamma * (1.0 - terminated) * next_value


def n_step_returns(rewards, terminated, last, gamma):
    """Eq. (10), the n-step target that generalizes (3) and (4) (Sutton 1988; Rainbow, Hessel
    et al. 2018): y = sum_{j<m} gamma^j r_{t+j} + gamma^m (1 - terminated) Q^(s_{t+m}, a*).

    rewards, terminated, last: (B, n) for the steps t, ..., t+n-1 of each sample; last marks the
    last stored step of an episode (truncated by the time limit, or the newest step). The sum
    stops after m steps: n, or fewer at a crash (no bootstrap) or at `last` (bootstrap from the
    state reached, as (3) does at a time limit; learn discounts it by gamma^m). Returns numpy
    (returns, terminated, m), each (B,); n = 1 gives (r, terminated, 1): eqs. (3) and (4)."""
    # Exercise 11 (eq. 10): n-step returns
    ends = (terminated > 0) | last
    ends[:, -1] = True  # the window ends after n steps at the latest
    steps = ends.argmax(axis=1) + 1
    j = np.arange(rewards.shape[1])
    returns = (rewards * np.where(j < steps[:, None], gamma ** j, 0.0)).sum(axis=1)
    done = terminated[np.arange(len(steps)), steps - 1]
    return returns.astype(np.float32), done.astype(np.float32), steps


def td_errors(targets, q_taken):
    """TD error of eq. (6): delta_j = y_j - Q(phi_j, a_j; theta), per sample (B,)."""
    # Exercise 4 (eq. 6): the TD error
    return targets - q_taken


def huber_loss(delta, weights=None):
    """True Huber loss with threshold 1: 0.5 x^2 for |x| <= 1, |x| - 0.5 beyond; batch mean.
    Its gradient is x inside and sign(x) outside: continuous, bounded by 1. `weights` (B,) are
    the importance-sampling weights of prioritized replay (None: all 1)."""
    # Exercise 5: the Huber loss
    per_sample = F.huber_loss(delta, torch.zeros_like(delta), reduction="none", delta=1.0)
    return (per_sample if weights is None else per_sample * weights).mean()


def paper_loss(delta, weights=None):
    """The paper's loss, eq. (5): min(|x|, x^2); batch mean; `weights` as in huber_loss. The
    original called it "Huber", but it has no 1/2: its gradient 2x reaches 2 just below |x| = 1
    and jumps down to 1 above it (original_game.md B7)."""
    # Exercise 6 (eq. 5): the paper's loss
    per_sample = torch.minimum(delta.abs(), delta * delta)
    return (per_sample if weights is None else per_sample * weights).mean()


def large_margin_loss(q, demo_actions, margin):
    """Eq. (12), DQfD's large-margin loss (Hester et al. 2018), per sample (B,):
    J_E = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E), l = 0 for a = a_E and `margin` otherwise.
    It is 0 once the demonstrator's action a_E beats every other by at least the margin, so the
    greedy policy imitates the teacher before the TD values are right. q: (B, A) Q(s, .)."""
    # Exercise 12 (eq. 12): the large-margin loss
    margins = torch.full_like(q, margin).scatter(1, demo_actions.unsqueeze(1), 0.0)
    q_demo = q.gather(1, demo_actions.unsqueeze(1)).squeeze(1)
    return (q + margins).max(dim=1).values - q_demo


def linear_epsilon(step, start, end, decay_steps):
    """Exploration rate: linear from `start` at step 0 to `end` at `decay_steps`, then constant.
    The original agent did not clamp it (original_game.md B16.3): below 0 after ~555k steps."""
    # Exercise 9: the epsilon schedule
    return end + (start - end) * max(0.0, 1.0 - step / decay_steps)


def late_learning_rate(step, lr, decay_start, total_steps):
    """Eq. (13): lr_t = lr up to t = N = decay_start (0: always), then lr (T - t) / (T - N), a
    line to 0 at T = total_steps: the updates shrink and the policy settles."""
    # Exercise 13 (eq. 13): the late learning rate
    return lr if decay_start == 0 or step <= decay_start else linear_epsilon(
        step - decay_start, lr, 0.0, total_steps - decay_start)


# Prioritized replay (Schaul et al. 2016): transitions with a large TD error (6) are replayed
# more often; importance-sampling weights, annealed with beta, correct the bias.
def importance_weights(ranks, alpha, beta):
    """Importance-sampling weights of rank-based prioritized replay (Schaul et al. 2016).

    w_i = (N P(i))^-beta / max_j w_j with P(i) proportional to rank_i^-alpha: the most often
    replayed transition (rank 1) gets the smallest weight, the largest weight of a batch is 1.
    ranks: 1-based (B,) ints -> (B,) float32. replay_ext's heap computes the same weights in C++;
    this copy is the exercise, and tests check that both agree."""
    ranks = np.asarray(ranks, dtype=np.float64)
    if ranks.size == 0 or ranks.min() < 1:
        raise ValueError(f"ranks must be a non-empty array of 1-based ranks, got {ranks}")
    # Exercise 7: importance-sampling weights
    return ((ranks / ranks.max()) ** (alpha * beta)).astype(np.float32)


def linear_beta(step, beta0, total_steps):
    """Prioritized replay's importance exponent: linear from beta0 at step 0 to 1 at total_steps,
    so the weights fully correct the sampling bias by the end, when the values matter most."""
    # Exercise 8: the beta schedule
    return min(1.0, beta0 + (1.0 - beta0) * step / total_steps)


class PrioritizedReplay(UniformReplay):
    """Rank-based prioritized replay (Schaul et al. 2016, appendix B2) with replay_ext's heap.

    Heap ids are ring slots. A new transition gets the current maximum priority (it is soon
    replayed); after each update its priority is |TD error| of eq. (6). A slot that no longer
    holds a complete transition is found when sampled: priority 0 sends it to the bottom."""

    def __init__(self, capacity, frame_shape, history, seed, alpha, batch_size, **options):
        from replay_ext import RankBasedHeap

        super().__init__(capacity, frame_shape, history, seed, **options)
        self.heap = RankBasedHeap(capacity, alpha=alpha, batch_size=batch_size, seed=seed)

    def add(self, frame, action, reward, terminated, episode_start):
        slot = super().add(frame, action, reward, terminated, episode_start)
        if not episode_start:
            self.heap.add(slot)
        return slot

    def sample(self, batch_size, beta):
        """One transition from each of batch_size rank segments, with importance weights."""
        for _ in range(1000):
            drawn = self.heap.sample(beta)
            k = self.num_added - 1 - (self.num_added - 1 - drawn.ids) % self.capacity
            bad = ~self._valid(k)
            if not bad.any():
                weights = importance_weights(drawn.ranks, self.heap.alpha, beta)
                return self._batch(drawn.ids, weights)
            self.heap.update_priorities(drawn.ids[bad], np.zeros(int(bad.sum())))
        raise RuntimeError(TOO_FEW_TRANSITIONS)

    def update_priorities(self, ids, priorities):
        self.heap.update_priorities(ids, priorities)


# The learning step.
@torch.no_grad()
def q_values(q_net, state, device):
    """Q(s, .) for one state (H, W, history*C) uint8 -> (A,) float numpy."""
    return q_net(torch.from_numpy(state).unsqueeze(0).to(device))[0].cpu().numpy()


LearnStats = collections.namedtuple("LearnStats", "loss mean_q td_errors")


def learn(q_net, target_net, optimizer, batch, args, device):
    """One gradient step on a minibatch: targets (3)/(4), TD errors (6), the loss (5) or Huber,
    then the optimizer's step (Adam by default, the paper's RMSProp with --optimizer rmsprop)."""
    # Exercise 10: the learning step
    states, actions, rewards, next_states, terminated, steps = (
        torch.from_numpy(x).to(device) for x in (*batch[:5], batch.steps))
    discounts = args.gamma ** steps  # gamma, or gamma^m after the m rewards of eq. (10)
    q_all = q_net(states)
    q_taken = q_all.gather(1, actions.unsqueeze(1)).squeeze(1)
    with torch.no_grad():  # y is a fixed target: no gradient flows through it
        next_q_target = target_net(next_states)
        if args.double:
            targets = double_dqn_target(rewards, terminated, discounts, q_net(next_states),
                                        next_q_target)
        elif args.double_bug:  # the original's bug (original_game.md B7): a* chosen on s, not s'
            targets = double_dqn_target(rewards, terminated, discounts, q_all, next_q_target)
        else:
            targets = q_learning_target(rewards, terminated, discounts, next_q_target)
    delta = td_errors(targets, q_taken)
    weights = None if not args.prioritized else torch.from_numpy(batch.weights).to(device)
    loss = (huber_loss if args.loss == "huber" else paper_loss)(delta, weights)
    if batch.demonstration is not None and batch.demonstration.any():  # DQfD: imitate too
        teacher = torch.from_numpy(batch.demonstration).to(device)
        loss = loss + args.demo_weight * large_margin_loss(q_all[teacher], actions[teacher],
                                                           args.demo_margin).mean()
    if not torch.isfinite(loss):  # stop before a nan or inf reaches the weights
        raise FloatingPointError(f"the loss is {loss.item()}")

    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if args.max_grad_norm > 0:
        nn.utils.clip_grad_norm_(q_net.parameters(), args.max_grad_norm)
    optimizer.step()
    return LearnStats(loss.item(), q_all.mean().item(), delta.detach().cpu().numpy())


@torch.no_grad()
def polyak_update(target_net, q_net, tau):
    """Q^ <- tau Q + (1 - tau) Q^ weight by weight: Q^ trails Q by about 1/tau updates."""
    for target, online in zip(target_net.parameters(), q_net.parameters()):
        target.lerp_(online, tau)


def make_optimizer(args, params):
    """Adam (the default), RMSProp as in the paper, or Adagrad. torch's RMSprop divides by
    sqrt(mean square) + eps, TensorFlow's by sqrt(mean square + 0.01) >= 0.1: eps 0.1 is close."""
    if args.optimizer == "rmsprop":
        return torch.optim.RMSprop(params, lr=args.learning_rate, alpha=args.rms_alpha,
                                   momentum=args.rms_momentum, eps=args.rms_eps)
    if args.optimizer == "adam":
        return torch.optim.Adam(params, lr=args.learning_rate, eps=args.adam_eps)
    return torch.optim.Adagrad(params, lr=args.learning_rate)


# The environment and the training loop (Mnih et al. 2015, Algorithm 1).
def make_env(args, render_mode=None, max_laps=None):
    import sim  # noqa: F401  (registers Racer-v0 and RacerTraffic-v0)

    # without the id's registered time limit: the env's own max_steps truncates (0: never)
    spec = dataclasses.replace(gym.spec("Racer-v0"), max_episode_steps=None)
    return gym.make(spec, track=args.track, track_seed=args.track_seed, traffic=args.traffic,
                    sprites=args.sprites, obs_mode=args.obs_mode, obs_width=args.obs_size,
                    obs_height=args.obs_size, action_set=args.action_set, reward=args.reward,
                    x_bound=args.x_bound, max_steps=args.max_episode_steps or None,
                    max_laps=max_laps, render_mode=render_mode)


def training_start_position(train_start, episode):
    """Where training episode number `episode` (0, 1, ...) starts: "random" (a random segment,
    at speed 0) or 0.0 (the start line); mixed starts alternate between the two."""
    if train_start == "mixed":
        return 0.0 if episode % 2 == 0 else "random"
    return "random" if train_start == "random" else 0.0


def demonstration_replay(episodes, frame_shape, args, options):
    """The teacher's episodes as a replay exactly their size: never overwritten (DQfD)."""
    replay = UniformReplay(sum(len(episode.frames) for episode in episodes), frame_shape,
                           args.history, args.seed + 1, **options)
    for episode in episodes:
        replay.add(episode.frames[0], 0, 0.0, False, episode_start=True)
        for step in zip(episode.frames[1:], episode.actions, episode.rewards, episode.terminated):
            replay.add(*step, episode_start=False)
    return replay


class TrainingState:
    """Everything that changes while training; trainer_plumbing saves and restores it exactly."""

    def __init__(self, args, device):
        self.env = make_env(args)
        self.n_actions = self.env.action_space.n
        self.q_net = make_network(dataclasses.asdict(args), device)
        self.target_net = copy.deepcopy(self.q_net).requires_grad_(False)
        self.optimizer = make_optimizer(args, self.q_net.parameters())
        shape = self.env.observation_space.shape
        options = {"n_step": args.n_step, "gamma": args.gamma,
                   "shift": 4 if args.augment == "shift" else 0}  # DrQ's 4 pixels at 84 x 84
        self.demo_batch = round(args.demo_ratio * args.batch_size) if args.demos else 0
        self.replay = (PrioritizedReplay(args.replay_size, shape, args.history, args.seed,
                                         args.per_alpha, args.batch_size - self.demo_batch,
                                         **options)
                       if args.prioritized else
                       UniformReplay(args.replay_size, shape, args.history, args.seed, **options))
        # DQfD: the teacher's episodes (a resumed run reads the copy its folder keeps)
        self.demo_episodes = plumbing.load_demonstrations(args, self.env) if args.demos else []
        self.demos = (demonstration_replay(self.demo_episodes, shape, args, options)
                      if args.demos else None)
        self.rng = np.random.default_rng(args.seed)  # the agent's own draws (epsilon-greedy)
        self.stack = FrameStack(args.history)
        self.train_start = args.train_start
        self.step = self.updates = self.episode = 0
        self.rolling = collections.deque(maxlen=1000)  # rewards of the last 1,000 steps
        self.best_score = -float("inf")  # the greedy evaluations' best mean turns completed
        self.resumed_at = []  # steps at which the run was resumed

    def episode_options(self):
        return {"start_position": training_start_position(self.train_start, self.episode)}

    def start_episode(self, seed=None):
        """Reset the env (seeded for the first episode, then from its own np_random). How the
        episode began and its actions are kept: enough to replay it to any moment on resume."""
        self.episode_seed, self.episode_actions = seed, []
        self.episode_rng_state = copy.deepcopy(self.env.unwrapped.np_random.bit_generator.state)
        obs, self.info = self.env.reset(seed=seed, options=self.episode_options())
        self.stack.reset(obs)
        self.replay.add(obs, 0, 0.0, False, episode_start=True)
        self.episode_reward, self.episode_losses, self.episode_qs = 0.0, [], []

    def store(self, action, obs, reward, terminated):
        """Keep the transition in the replay and move the agent's state on by one step."""
        self.replay.add(obs, action, reward, terminated, episode_start=False)
        self.stack.push(obs)
        self.episode_actions.append(action)
        self.episode_reward += reward
        self.rolling.append(reward)
        self.step += 1


def sample_minibatch(state, args, beta, demo_batch):
    """args.batch_size transitions: demo_batch of them the teacher's (DQfD), flagged in
    `demonstration`, the rest from the agent's replay."""
    if not demo_batch:
        return state.replay.sample(args.batch_size, beta)
    parts = [state.demos.sample(demo_batch)]
    if demo_batch < args.batch_size:
        parts.insert(0, state.replay.sample(args.batch_size - demo_batch, beta))
    batch = Batch(*(np.concatenate(field) for field in zip(*(part[:-1] for part in parts))))
    return batch._replace(demonstration=np.arange(args.batch_size) >= args.batch_size
                          - demo_batch)


def update(state, args, device, batch):
    """learn, then new priorities and the target net Q^ (copied every C updates, or averaged)."""
    state.optimizer.param_groups[0]["lr"] = late_learning_rate(
        state.step, args.learning_rate, args.lr_decay_start, args.total_steps)
    stats = learn(state.q_net, state.target_net, state.optimizer, batch, args, device)
    agent = slice(None) if batch.demonstration is None else ~batch.demonstration
    state.replay.update_priorities(batch.ids[agent], np.abs(stats.td_errors[agent]))
    state.updates += 1
    if args.target_tau > 0:
        polyak_update(state.target_net, state.q_net, args.target_tau)
    elif state.updates % args.target_period == 0:
        state.target_net.load_state_dict(state.q_net.state_dict())
    return stats


def train(args):
    """Deep Q-learning with experience replay and a target network, with the paper's options."""
    device = plumbing.select_device(args.device)
    plumbing.seed_everything(args.seed, device, args.threads)
    state = TrainingState(args, device)
    with plumbing.RunFolder(args, state) as run:  # resumes a stopped run; saves on the way out
        # DQfD's pre-training: the teacher's transitions alone, before the agent acts
        while state.step == 0 and state.updates < args.demo_pretrain_steps and not run.stop_signal:
            update(state, args, device, sample_minibatch(state, args, 1.0, args.batch_size))
        while state.step < args.total_steps and not run.stop_signal:
            # act epsilon-greedily; the first learning_starts steps are uniformly random
            learning = state.step >= args.learning_starts
            epsilon = linear_epsilon(state.step, args.eps_start, args.eps_end,
                                     args.eps_decay_steps)
            explore = state.rng.random() < epsilon
            if not learning or explore:
                action = int(state.rng.integers(state.n_actions))
            else:
                action = int(q_values(state.q_net, state.stack.state(), device).argmax())
            # observe the next frame and reward, store the transition
            obs, reward, terminated, truncated, state.info = state.env.step(action)
            state.store(action, obs, reward, terminated)
            # sample a minibatch from the replay (and the teacher's) and learn from it
            if learning and state.step % args.train_frequency == 0:
                beta = linear_beta(state.step, args.per_beta0, args.total_steps)
                stats = update(state, args, device,
                               sample_minibatch(state, args, beta, state.demo_batch))
                state.episode_losses.append(stats.loss)
                state.episode_qs.append(stats.mean_q)
            if args.prioritized and state.step % args.per_sort_every == 0:
                state.replay.heap.sort()
            # log the episode that ended and start the next, evaluate greedily, save
            if terminated or truncated:
                run.log_episode(state, epsilon)
                state.episode += 1
                state.start_episode()
            if learning and state.step % args.eval_every == 0:
                run.log_evaluation(state, functools.partial(greedy_evaluation, state.q_net, args,
                                                            device))
            if state.step % args.checkpoint_every == 0:
                run.save_checkpoint(state)
            run.progress(state)
    return run.summary


# Evaluation: greedy driving from random starts (the paper's generalisation test).
def greedy_policy(q_net, device):
    """The policy argmax_a Q(s, a), with its Q-values, in drive_episodes' form."""
    def policy(state, env):
        qs = q_values(q_net, state, device)
        return int(qs.argmax()), qs
    return policy


def greedy_evaluation(q_net, args, device, gif="", gif_steps=None):
    """During training: the totals of the paper's test and the diverse one (gif: the first diverse
    episode only, drawn), own env, seeds from args.eval_seed, no global RNG: the run goes on."""
    eval_args = dataclasses.replace(args, seed=args.eval_seed, json="", gif=gif,
                                    gif_steps=gif_steps or args.gif_steps,
                                    episodes=1 if gif else args.episodes)
    return {starts: drive_episodes(dataclasses.replace(eval_args, eval_starts=starts),
                                   greedy_policy(q_net, device), "training", quiet=True)["total"]
            for starts in (("diverse",) if gif else ("line", "diverse"))}


def drive_episodes(args, policy, label, quiet=False):
    """Drive args.episodes episodes from args.eval_starts after random_start_steps random actions
    to a crash or args.eval_laps laps; print (unless quiet) and return the results. policy(state,
    env) -> (action, Q-values or None): the agent, its evaluations or experiments/baselines.py."""
    env = make_env(args, render_mode="rgb_array" if args.gif else None, max_laps=args.eval_laps)
    stack = FrameStack(args.history)
    episodes, gif_frames = [], []
    for episode in range(args.episodes):
        obs, info = env.reset(seed=args.seed + episode, options={
            "random_start_steps": args.random_start_steps,
            **plumbing.evaluation_start(args.eval_starts, args.seed + episode)})
        stack.reset(obs)
        speeds, lap_times, terminated, truncated = [], [], False, False
        while not (terminated or truncated):
            action, qs = policy(stack.state(), env)
            if args.gif and episode == 0 and len(gif_frames) < args.gif_steps:
                gif_frames.append(plumbing.annotate(env.render(), qs, action,
                                                    env.unwrapped.action_names))
            lap = info["lap"]
            obs, _, terminated, truncated, info = env.step(action)
            stack.push(obs)
            speeds.append(info["speed"] / info["max_speed"])
            if info["lap"] > lap:
                lap_times.append(info["last_lap_time"])
        episodes.append(plumbing.episode_result(episode, info, terminated, speeds, lap_times))
        if not quiet:
            plumbing.print_episode(episodes[-1])
    env.close()
    return plumbing.evaluation_summary(args, label, episodes, env.unwrapped.track.length,
                                       gif_frames, quiet)


def evaluate(args, weights):
    """Greedy driving with a checkpoint's weights (args holds the settings it was built for)."""
    device = plumbing.select_device(args.device)
    plumbing.seed_everything(args.seed, device, args.threads)
    q_net = make_network(dataclasses.asdict(args), device)
    q_net.load_state_dict(weights)
    q_net.eval()
    return drive_episodes(args, greedy_policy(q_net, device), args.eval)


def main(argv=None):
    """Check the command line (bad input: one line, exit 2); train or evaluate, its summary."""
    args, weights = plumbing.parse_settings(Args, make_network, argv)
    with plumbing.OneLineErrors(), plumbing.silent_bug(sys.modules[__name__], args):
        return evaluate(args, weights) if args.eval else train(args)


def cli():
    """The `dqn-racer` command: exit code 0 when done, 130/143 after SIGINT/SIGTERM (saved)."""
    sys.exit(plumbing.exit_code(main()))


if __name__ == "__main__":
    cli()
