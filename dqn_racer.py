"""DQN Racer: a Deep Q-Network learns to drive a pseudo-3D racing car from pixels.

One readable script, in the order of the Methods section of "Deep Reinforcement Learning for
Simulated Autonomous Vehicle Control" (Yu, Palefsky-Smith, Bedi; CS231n): the Nature CNN of
Figure 1, experience replay, the Q-learning error with a target network (eqs. 1-3), Double DQN
(4), the loss (5), prioritized replay with TD errors (6); then the training loop, checkpoints and
evaluation. Search for "(4)" to find equation (4).

A run writes runs/<name>/: config.json, metrics.csv (one row per episode), evaluations.csv (a
greedy evaluation every --eval-every steps), step_<N>.pt every --checkpoint-every steps, last.pt,
best.pt (the weights that drove furthest in those evaluations; each .pt holds the config the net
was built for, for --eval), resume.state (everything --resume needs) and summary.json. Ctrl-C
saves all of them before exiting.

    python dqn_racer.py                                   # train with the default settings
    python dqn_racer.py --help                            # every option of the paper is a flag
    python dqn_racer.py --resume runs/NAME                # continue a stopped run exactly
    python dqn_racer.py --eval runs/NAME/best.pt --episodes 10 --seed 3 --json summary.json
"""
import argparse
import collections
import copy
import csv
import dataclasses
import json
import math
import os
import pickle
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm


def arg(default, help, choices=None):
    """A dataclass field that carries its command-line help (and allowed values)."""
    return field(default=default, metadata={"help": help, "choices": choices})


@dataclass
class Args:
    """All settings of a run. Defaults: the paper's best configuration (reward R2, 3 actions, RGB,
    history 1, lr 1e-4) with Double DQN and the true Huber loss, on Racer-v0.

    Defaults that differ from the paper on purpose, each measured (tutorial.md, section 16;
    results/README.md):
    - optimizer adam (paper: RMSProp, momentum 0.95): the best weights of three Adam runs drove
      a full lap in 10, 10 and 9 of 10 held-out episodes within 150,000 steps; RMSProp in 6, 9
      and 10 within 200,000 (keep the paper's with --optimizer rmsprop; --rms-eps says why 0.1);
    - eps_decay_steps 50,000 and eps_end 0.01 (paper: 1 -> 0.1 over 500,000): exploration ends
      episodes within a few steps, so with the paper's schedule the replay holds almost nothing
      but the first segments of the lap;
    - target_period 250 updates (paper: 10,000): Q holds about one step of reward per copy of
      the target net, and the paper's value copies it only a few times in a run;
    - train_start random (paper: the start line): every curve is in the replay from the start;
    - x_bound 1.0 (paper's code: 0.8, exactly where R2's outer lane ends): an episode ends when
      the car leaves the road;
    - learning_starts 20,000 (paper: 50,000) and replay_size 100,000 frames (paper: 300,000):
      100k RGB 84x84 frames are 2.1 GB, so a run fits in 4 GB of RAM.
    The paper's values: --optimizer rmsprop --rms-eps 0.1 --eps-end 0.1 --eps-decay-steps 500000
    --target-period 10000 --train-start line --x-bound 0.8 --learning-starts 50000
    --replay-size 300000.
    """

    # run
    run_name: str = arg("", "name of the run folder runs/<name>; empty: racer_s<seed>_<time>")
    runs_dir: str = arg("runs", "folder that holds the runs")
    seed: int = arg(1, "seed of the agent, the network and the env (same seed -> same run on CPU)")
    device: str = arg("auto", "torch device: auto (cuda if available), cpu or cuda",
                      ["auto", "cpu", "cuda"])
    threads: int = arg(0, "torch CPU threads (0: one per core)")
    total_steps: int = arg(150_000, "agent steps to train for (one agent step = 4 game frames)")
    checkpoint_every: int = arg(25_000, "save a checkpoint every this many agent steps")
    tensorboard: bool = arg(False, "also write TensorBoard scalars (needs the tensorboard package)")
    resume: str = arg("", "continue the stopped run in this folder (runs/<name>) exactly")
    # environment
    track: str = arg("v2", "track", ["v2", "v4", "easy", "straight", "random"])
    track_seed: int = arg(0, "layout of --track random (each seed gives another track)")
    traffic: int = arg(0, "number of traffic cars (RacerTraffic-v0: --track v4 --traffic 200 "
                       "--sprites)")
    sprites: bool = arg(False, "roadside sprites (trees, billboards) that end an episode when hit")
    reward: str = arg("R2", "reward function of the paper: R1 (eq. 8), R2 (eq. 9) or another of "
                      "sim.rewards.REWARDS")
    action_set: str = arg("3", "actions: 3 (faster + left/right/straight) or 9 (all keys)",
                          ["3", "9"])
    obs_mode: str = arg("rgb", "observation: rgb (3 channels) or gray (1 channel)", ["rgb", "gray"])
    obs_size: int = arg(84, "observation width and height in pixels (the paper: 84)")
    history: int = arg(1, "frames stacked into one state (the paper: 4 with gray, then 1 with rgb)",
                       [1, 4])
    train_start: str = arg("random", "where training episodes start: random (a random segment of "
                           "the lap), line (the start line, as the paper) or mixed (every other "
                           "episode at the line)", ["random", "line", "mixed"])
    x_bound: float = arg(1.0, "the episode ends when |x| exceeds this: 1.0 = off the road "
                         "(road edges at +-1; the paper's code: 0.8)")
    max_episode_steps: int = arg(5_000, "truncate an episode after this many agent steps "
                                 "(the paper had no limit; truncation bootstraps, see (3))")
    # Q-learning (eqs. 1-6)
    gamma: float = arg(0.99, "discount factor gamma of eq. (1)")
    double: bool = arg(True, "Double DQN targets, eq. (4) (off: the DQN target, eq. (3))")
    double_bug: bool = arg(False, "reproduce the original project's Double DQN bug: argmax of the "
                           "online Q on s instead of s' (spec B7)")
    loss: str = arg("huber", "huber: true Huber loss (delta 1); paper: min(|x|, x^2) of eq. (5)",
                    ["huber", "paper"])
    prioritized: bool = arg(False, "rank-based prioritized replay (Schaul et al.), priorities from "
                            "the TD errors of eq. (6)")
    per_alpha: float = arg(0.7, "prioritized replay: priority exponent alpha")
    per_beta0: float = arg(0.5, "prioritized replay: importance exponent beta, annealed to 1")
    per_sort_every: int = arg(100_000, "prioritized replay: re-sort the heap every this many "
                              "agent steps (Schaul et al.: 1,000,000)")
    # training
    replay_size: int = arg(100_000, "replay capacity in transitions (one stored frame each)")
    batch_size: int = arg(32, "minibatch size")
    learning_starts: int = arg(20_000, "uniformly random steps that fill the replay before "
                               "learning (the paper: 50,000)")
    train_frequency: int = arg(4, "one gradient update every this many agent steps")
    target_period: int = arg(250, "copy the online net to the target net every this many "
                             "gradient updates, C (the paper: 10,000)")
    eps_start: float = arg(1.0, "exploration epsilon at step 0")
    eps_end: float = arg(0.01, "final exploration epsilon (the paper: 0.1)")
    eps_decay_steps: int = arg(50_000, "agent steps over which epsilon falls linearly "
                               "(the paper: 500,000)")
    optimizer: str = arg("adam", "update rule (the paper: rmsprop; adam drove better here, see "
                         "results/README.md)", ["rmsprop", "adam", "adagrad"])
    learning_rate: float = arg(1e-4, "learning rate (the paper's best: 1e-4)")
    rms_alpha: float = arg(0.95, "RMSProp squared-gradient decay")
    rms_momentum: float = arg(0.95, "RMSProp momentum")
    rms_eps: float = arg(0.1, "RMSProp epsilon; torch adds it outside the sqrt, so 0.1 damps "
                         "about as much as the paper's 0.01 inside TensorFlow's (make_optimizer)")
    max_grad_norm: float = arg(0.0, "clip the gradient norm to this (0: no clipping)")
    eval_every: int = arg(10_000, "training: every this many steps drive the greedy agent as "
                          "--eval does (seeds from --eval-seed) and keep the best as best.pt")
    eval_seed: int = arg(100, "training: first seed of those evaluations (report results on "
                         "other seeds: they chose best.pt)")
    # evaluation
    eval: str = arg("", "evaluate this checkpoint instead of training")
    episodes: int = arg(10, "evaluation episodes")
    eval_laps: int = arg(2, "an evaluation episode ends at a crash or after this many laps")
    random_start_steps: int = arg(10, "evaluation: random actions before the agent drives "
                                  "(the paper's generalisation test)")
    json: str = arg("", "evaluation: write the summary to this JSON file")
    gif: str = arg("", "evaluation: write the first episode as a GIF with Q-values to this file")
    gif_steps: int = arg(500, "evaluation: at most this many frames in the GIF")


# Settings a checkpoint's network depends on; evaluation and --resume must agree with them.
NETWORK_KEYS = ("action_set", "obs_mode", "obs_size", "history")
# The world a run trained in: --eval drives there too unless the command line says otherwise.
WORLD_KEYS = ("track", "track_seed", "traffic", "sprites", "x_bound")
# Settings that may change when a run is resumed.
RESUMABLE_KEYS = ("resume", "total_steps", "device", "threads", "checkpoint_every", "tensorboard")


def build_parser():
    """An argparse parser with one --flag per Args field; bools get --flag / --no-flag."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     argument_default=argparse.SUPPRESS)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        help_text = f"{f.metadata['help']} (default: {f.default})"
        if f.type is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, help=help_text)
        else:
            parser.add_argument(flag, type=f.type, choices=f.metadata["choices"], help=help_text,
                                metavar=f.name.upper() if f.metadata["choices"] is None else None)
    return parser


def validate(args):
    """Raise ValueError naming the first bad setting."""
    import sim.rewards

    for f in dataclasses.fields(Args):
        value, choices = getattr(args, f.name), f.metadata["choices"]
        # argparse checks choices too, Args(...) in code does not
        if choices is not None and value not in choices:
            raise ValueError(f"--{f.name.replace('_', '-')} {value!r} is unknown; "
                             f"choose one of {choices}")
        # nan passes every comparison below, inf most of them
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"--{f.name.replace('_', '-')} must be a finite number, got {value}")

    positive = ("obs_size", "total_steps", "checkpoint_every", "max_episode_steps", "replay_size",
                "batch_size", "train_frequency", "target_period", "eps_decay_steps",
                "per_sort_every", "eval_every", "episodes", "eval_laps", "gif_steps")
    for name in positive:
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ("track_seed", "traffic", "learning_starts", "threads", "random_start_steps",
                 "max_grad_norm", "rms_eps", "seed", "eval_seed"):
        if getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.reward not in sim.rewards.REWARDS:
        raise ValueError(f"--reward {args.reward!r} is unknown; choose one of "
                         f"{sorted(sim.rewards.REWARDS)}")
    if args.obs_size < 36:
        raise ValueError(f"--obs-size must be >= 36 for the Nature CNN, got {args.obs_size}")
    if args.batch_size > args.replay_size:
        raise ValueError(f"--batch-size {args.batch_size} is larger than --replay-size "
                         f"{args.replay_size}")
    if args.learning_starts < args.batch_size:
        raise ValueError(f"--learning-starts must be >= --batch-size ({args.batch_size}) so the "
                         f"first minibatch can be drawn, got {args.learning_starts}")
    if args.double and args.double_bug:
        raise ValueError("--double and --double-bug exclude each other: use --no-double "
                         "--double-bug for the original project's target")
    for name in ("gamma", "eps_start", "eps_end", "per_alpha", "per_beta0", "rms_alpha",
                 "rms_momentum"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1], got "
                             f"{getattr(args, name)}")
    if args.learning_rate <= 0:
        raise ValueError(f"--learning-rate must be > 0, got {args.learning_rate}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available")


# ---------------------------------------------------------------------------------------------
# Figure 1: the Nature CNN (Mnih et al. 2015).
# ---------------------------------------------------------------------------------------------


class QNetwork(nn.Module):
    """conv 8x8/4 x32 - conv 4x4/2 x64 - conv 3x3/1 x64 - fc 512 - one Q-value per action.

    Input: uint8 states (B, H, W, history*C), channels last like the env's frames, scaled to
    [0, 1] here. The original fed raw 0-255 values into weights of std 0.1 (spec B16.5); we use
    PyTorch's default initialisation on scaled inputs.
    """

    def __init__(self, in_channels, n_actions, obs_size=84):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, 32, kernel_size=8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        side = ((obs_size - 8) // 4 + 1 - 4) // 2 + 1 - 2  # 84 -> 20 -> 9 -> 7
        self.head = nn.Sequential(nn.Linear(64 * side * side, 512), nn.ReLU(),
                                  nn.Linear(512, n_actions))

    def forward(self, states):
        x = states.permute(0, 3, 1, 2).float() / 255.0
        return self.head(self.features(x))


def make_network(config, device):
    """The Q-network for a config dict or Args holding the NETWORK_KEYS."""
    channels = (3 if config["obs_mode"] == "rgb" else 1) * config["history"]
    n_actions = int(config["action_set"])
    return QNetwork(channels, n_actions, config["obs_size"]).to(device)


# ---------------------------------------------------------------------------------------------
# Experience replay. Each frame is stored once, in a ring buffer; a transition is the frame in
# slot i (s'), the frame before it (s) and the action, reward and terminated flag stored with
# slot i. Slots flagged episode_start hold the first frame of an episode and no transition.
# ---------------------------------------------------------------------------------------------


class Batch(NamedTuple):
    states: np.ndarray        # (B, H, W, history*C) uint8
    actions: np.ndarray       # (B,) int64
    rewards: np.ndarray       # (B,) float32
    next_states: np.ndarray   # (B, H, W, history*C) uint8
    terminated: np.ndarray    # (B,) float32, 1.0 where the episode ended at s'
    weights: np.ndarray       # (B,) float32 importance weights (all 1 for uniform replay)
    ids: np.ndarray           # (B,) int64 ring slots of the transitions


class UniformReplay:
    """Ring buffer of frames; samples transitions (s, a, r, s', terminated) uniformly.

    States are rebuilt on sampling by stacking `history` frames, oldest first, along the channel
    axis. Frames before an episode's first frame are replaced by that first frame (as DQN does).
    A transition is only sampled while all the frames it needs are still stored: the oldest
    slots, whose earlier frames the write head has overwritten, are skipped.
    """

    def __init__(self, capacity, frame_shape, history, seed):
        self.capacity, self.history = capacity, history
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
        """(B, history+1) frame numbers k, k-1, ... with the walk stopped at an episode start.

        Column 0 is s' 's newest frame, column 1 is s 's newest frame. The walk may step below
        the oldest stored frame; _valid rejects those transitions.
        """
        numbers = [k, k - 1]
        for _ in range(self.history - 1):
            newest = numbers[-1]
            numbers.append(np.where(self.episode_start[newest % self.capacity], newest, newest - 1))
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

    def _batch(self, slots, weights):
        k = self.num_added - 1 - (self.num_added - 1 - slots) % self.capacity  # slot -> number
        numbers = self._frame_numbers(k)
        return Batch(self._stack(numbers[:, 1:]), self.actions[slots], self.rewards[slots],
                     self._stack(numbers[:, :-1]), self.terminated[slots], weights, slots)

    def sample(self, batch_size, beta=None):
        """batch_size transitions drawn uniformly with replacement (beta is unused here)."""
        oldest = max(0, self.num_added - self.capacity)
        k = self.rng.integers(oldest, self.num_added, size=batch_size)
        for _ in range(1000):
            bad = ~self._valid(k)
            if not bad.any():
                return self._batch(k % self.capacity, np.ones(batch_size, dtype=np.float32))
            k[bad] = self.rng.integers(oldest, self.num_added, size=int(bad.sum()))
        raise RuntimeError("the replay holds almost no complete transitions; raise "
                           "--learning-starts")

    def update_priorities(self, ids, td_errors):
        """Uniform replay has no priorities."""

    def state_dict(self):
        """Everything but the frames (saved separately so a 2 GB array is never copied)."""
        return {name: getattr(self, name) for name in
                ("actions", "rewards", "terminated", "episode_start", "num_added", "rng")}

    def load_state_dict(self, state):
        for name, value in state.items():
            setattr(self, name, value)


class FrameStack:
    """The agent's current state: the last `history` frames, the first frame repeated at a reset
    (the same rule the replay uses to rebuild states)."""

    def __init__(self, history):
        self.frames = collections.deque(maxlen=history)

    def reset(self, frame):
        self.frames.extend([frame] * self.frames.maxlen)

    def push(self, frame):
        self.frames.append(frame)

    def state(self):
        return np.concatenate(self.frames, axis=-1)


# ---------------------------------------------------------------------------------------------
# Q-learning: the error of eqs. (1)-(3) with the target network Q^ (a copy of the online net,
# refreshed every C = --target-period updates in train()), Double DQN (4), the loss (5) and the
# TD error (6).
# Each takes batched tensors; `terminated` is 1.0 where the episode really ended (a crash or
# leaving the road). An episode cut off by a time limit (truncated) is NOT terminal: its next
# state still has a value, so the target bootstraps from it. Hence (1 - terminated), never
# (1 - done).
# ---------------------------------------------------------------------------------------------


def q_learning_target(rewards, terminated, gamma, next_q_target):
    """DQN target of eqs. (2)/(3): y = r + gamma (1 - terminated) max_a' Q^(s', a').

    next_q_target: (B, A) target-network values Q^(s', .). Eq. (1) is the same with the online
    net in place of the target net Q^.
    """
    return rewards + gamma * (1.0 - terminated) * next_q_target.max(dim=1).values


def double_dqn_target(rewards, terminated, gamma, next_q_online, next_q_target):
    """Double DQN target of eq. (4): y = r + gamma (1 - terminated) Q^(s', argmax_a Q(s', a)).

    The ONLINE net selects the action on s' (next_q_online), the TARGET net evaluates it
    (next_q_target); separating selection from evaluation reduces the overestimation of max.
    Ties in the argmax go to the lowest action index (torch.argmax).
    """
    best_next_action = next_q_online.argmax(dim=1, keepdim=True)
    next_value = next_q_target.gather(1, best_next_action).squeeze(1)
    return rewards + gamma * (1.0 - terminated) * next_value


def buggy_double_dqn_target(rewards, terminated, gamma, q_online_s, next_q_target):
    """The original project's "double DQN" (spec B7, B16.1), kept for the silent-bug lab.

    Like eq. (4) but the online net's argmax is taken on the CURRENT state s (q_online_s), not on
    s'. It trains without any error message and simply learns worse values.
    """
    wrong_action = q_online_s.argmax(dim=1, keepdim=True)
    next_value = next_q_target.gather(1, wrong_action).squeeze(1)
    return rewards + gamma * (1.0 - terminated) * next_value


def td_errors(targets, q_taken):
    """TD error of eq. (6): delta_j = y_j - Q(phi_j, a_j; theta), per sample (B,)."""
    return targets - q_taken


def huber_loss(delta, weights=None):
    """True Huber loss with threshold 1: 0.5 x^2 for |x| <= 1, |x| - 0.5 beyond; batch mean.

    Its gradient is x inside and sign(x) outside: continuous, bounded by 1. `weights` (B,) are
    the importance-sampling weights of prioritized replay (None: all 1).
    """
    per_sample = F.huber_loss(delta, torch.zeros_like(delta), reduction="none", delta=1.0)
    if weights is not None:
        per_sample = per_sample * weights
    return per_sample.mean()


def paper_loss(delta, weights=None):
    """The paper's loss, eq. (5): min(|x|, x^2); batch mean.

    The original project called it "Huber", but it has no factor 1/2: it equals x^2 for |x| < 1
    and |x| beyond, so its gradient 2x reaches 2 just below |x| = 1 and jumps down to 1 above it
    (spec B7). Kept for comparison; `weights` as in huber_loss.
    """
    per_sample = torch.minimum(delta.abs(), delta * delta)
    if weights is not None:
        per_sample = per_sample * weights
    return per_sample.mean()


def linear_epsilon(step, start, end, decay_steps):
    """Exploration rate: linear from `start` at step 0 to `end` at `decay_steps`, then constant.

    The original agent forgot to clamp it (spec B16.3): epsilon went below 0.1, and below 0 after
    ~555k steps.
    """
    return end + (start - end) * max(0.0, 1.0 - step / decay_steps)


# ---------------------------------------------------------------------------------------------
# Prioritized replay (Schaul et al. 2016): transitions with a large TD error (6) are replayed
# more often; importance-sampling weights, annealed with beta, correct the bias.
# ---------------------------------------------------------------------------------------------


def importance_weights(ranks, alpha, beta):
    """Importance-sampling weights of rank-based prioritized replay (Schaul et al. 2016).

    w_i = (N P(i))^-beta / max_j w_j with P(i) proportional to rank_i^-alpha. N and the
    normaliser of P cancel in the ratio, leaving w_i = (rank_i / max rank in the batch)^(alpha
    beta): the largest weight of a batch is exactly 1 and the most often replayed (rank 1) gets
    the smallest. ranks: 1-based (B,) ints -> (B,) float32.
    """
    ranks = np.asarray(ranks, dtype=np.float64)
    if ranks.size == 0 or ranks.min() < 1:
        raise ValueError(f"ranks must be a non-empty array of 1-based ranks, got {ranks}")
    return ((ranks / ranks.max()) ** (alpha * beta)).astype(np.float32)


class PrioritizedReplay(UniformReplay):
    """Rank-based prioritized replay (Schaul et al. 2016, appendix B2) with replay_ext's heap.

    Heap ids are ring slots. A new transition gets the current maximum priority (so it ranks at
    the top and is soon replayed); after each update its priority becomes |TD error| of eq. (6).
    A slot that no longer holds a complete transition (an episode's first frame, or a frame
    whose predecessor was overwritten) is found when it is sampled: its priority is set to 0,
    which moves it to the bottom of the heap, and the batch is drawn again. The heap returns the
    ranks it drew; importance_weights turns them into the batch's weights.
    """

    def __init__(self, capacity, frame_shape, history, seed, alpha, batch_size):
        from replay_ext import RankBasedHeap

        super().__init__(capacity, frame_shape, history, seed)
        self.heap = RankBasedHeap(capacity, alpha=alpha, batch_size=batch_size, seed=seed)

    def add(self, frame, action, reward, terminated, episode_start):
        slot = super().add(frame, action, reward, terminated, episode_start)
        if not episode_start:
            self.heap.add(slot)
        return slot

    def sample(self, batch_size, beta):
        """One transition from each of batch_size rank segments, with importance weights."""
        for _ in range(1000):
            slots, _, ranks = self.heap.sample(beta, return_ranks=True)
            k = self.num_added - 1 - (self.num_added - 1 - slots) % self.capacity
            bad = ~self._valid(k)
            if not bad.any():
                return self._batch(slots, importance_weights(ranks, self.heap.alpha, beta))
            self.heap.update(slots[bad], np.zeros(int(bad.sum())))
        raise RuntimeError("the replay holds almost no complete transitions; raise "
                           "--learning-starts")

    def update_priorities(self, ids, td_errors):
        self.heap.update(ids, np.abs(td_errors))

    def state_dict(self):
        return {**super().state_dict(), "heap": self.heap}


def make_replay(args, frame_shape):
    if args.prioritized:
        return PrioritizedReplay(args.replay_size, frame_shape, args.history, args.seed,
                                 args.per_alpha, args.batch_size)
    return UniformReplay(args.replay_size, frame_shape, args.history, args.seed)


def linear_beta(step, beta0, total_steps):
    """Prioritized replay's importance exponent: linear from beta0 at step 0 to 1 at total_steps.

    Schaul et al. anneal beta to 1 so the importance weights fully correct the sampling bias by the
    end of training, when the value estimates matter most.
    """
    return min(1.0, beta0 + (1.0 - beta0) * step / total_steps)


# ---------------------------------------------------------------------------------------------
# Acting and learning.
# ---------------------------------------------------------------------------------------------


@torch.no_grad()
def q_values(q_net, state, device):
    """Q(s, .) for one state (H, W, history*C) uint8 -> (A,) float numpy."""
    return q_net(torch.from_numpy(state).unsqueeze(0).to(device))[0].cpu().numpy()


class LearnStats(NamedTuple):
    loss: float
    mean_q: float
    td_errors: np.ndarray


def learn(q_net, target_net, optimizer, batch, args, device):
    """One gradient step on a minibatch: targets (3)/(4), TD errors (6), loss, RMSProp step."""
    states = torch.from_numpy(batch.states).to(device)
    next_states = torch.from_numpy(batch.next_states).to(device)
    actions = torch.from_numpy(batch.actions).to(device)
    rewards = torch.from_numpy(batch.rewards).to(device)
    terminated = torch.from_numpy(batch.terminated).to(device)

    q_all = q_net(states)
    q_taken = q_all.gather(1, actions.unsqueeze(1)).squeeze(1)
    with torch.no_grad():
        next_q_target = target_net(next_states)
        if args.double:
            targets = double_dqn_target(rewards, terminated, args.gamma, q_net(next_states),
                                        next_q_target)
        elif args.double_bug:
            targets = buggy_double_dqn_target(rewards, terminated, args.gamma, q_all,
                                              next_q_target)
        else:
            targets = q_learning_target(rewards, terminated, args.gamma, next_q_target)
    delta = td_errors(targets, q_taken)
    weights = None if not args.prioritized else torch.from_numpy(batch.weights).to(device)
    loss = (huber_loss if args.loss == "huber" else paper_loss)(delta, weights)

    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if args.max_grad_norm > 0:
        nn.utils.clip_grad_norm_(q_net.parameters(), args.max_grad_norm)
    optimizer.step()
    return LearnStats(loss.item(), q_all.mean().item(), delta.detach().cpu().numpy())


def make_optimizer(args, params):
    """Adam (the default, torch's betas and eps), RMSProp as in the paper (lr 1e-4, decay 0.95,
    momentum 0.95, eps 0.01 in TensorFlow's formula) or Adagrad.

    torch's RMSprop divides by sqrt(mean square) + eps, TensorFlow's (the paper's) by
    sqrt(mean square + eps). The paper's eps = 0.01 keeps TensorFlow's denominator at least 0.1;
    in torch it would allow 0.01, steps up to 10x larger where gradients are small. So the
    default here is eps = 0.1: at least 0.1 too, and within a factor sqrt(2) of TensorFlow's
    denominator everywhere (results/README.md, "RMSProp damping").
    """
    if args.optimizer == "rmsprop":
        return torch.optim.RMSprop(params, lr=args.learning_rate, alpha=args.rms_alpha,
                                   momentum=args.rms_momentum, eps=args.rms_eps)
    if args.optimizer == "adam":
        return torch.optim.Adam(params, lr=args.learning_rate)
    return torch.optim.Adagrad(params, lr=args.learning_rate)


# ---------------------------------------------------------------------------------------------
# Environment, seeding, files.
# ---------------------------------------------------------------------------------------------


def make_env(args, render_mode=None, max_laps=None):
    import sim  # noqa: F401  (registers Racer-v0 and RacerTraffic-v0)

    return gym.make("Racer-v0", track=args.track, track_seed=args.track_seed,
                    traffic=args.traffic, sprites=args.sprites,
                    obs_mode=args.obs_mode,
                    obs_width=args.obs_size, obs_height=args.obs_size, action_set=args.action_set,
                    reward=args.reward, x_bound=args.x_bound, max_steps=args.max_episode_steps,
                    max_laps=max_laps, render_mode=render_mode)


def training_start_position(train_start, episode):
    """Where training episode number `episode` (0, 1, ...) starts: "random" (a random segment,
    at speed 0) or 0.0 (the start line). Mixed starts alternate, so the replay holds both every
    curve of the lap and the opening curves taken while still accelerating from the line, which
    is how every evaluation begins."""
    if train_start == "mixed":
        return 0.0 if episode % 2 == 0 else "random"
    return "random" if train_start == "random" else 0.0


def select_device(name):
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def seed_everything(seed, device, threads):
    """Seeds python, numpy and torch and asks torch for deterministic kernels."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    # CPU runs are exact; on CUDA an op without a deterministic kernel only warns
    torch.use_deterministic_algorithms(True, warn_only=device.type == "cuda")
    # On a 2-core laptop the env and the network take turns, so torch may use every core.
    torch.set_num_threads(threads or os.cpu_count() or 1)


def atomic_write(path, write):
    """Call write(file) on a temporary file, then rename it over `path`: a crash mid-write never
    leaves a broken file."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def network_config(args):
    return {key: getattr(args, key) for key in NETWORK_KEYS}


def save_weights(path, q_net, args, step):
    """A small checkpoint for evaluation: the weights plus the config the network was built for."""
    config = {**network_config(args), "step": step, "args": dataclasses.asdict(args)}
    checkpoint = {"model": q_net.state_dict(), "config": config}
    atomic_write(path, lambda f: torch.save(checkpoint, f))


def load_weights(path):
    """(state_dict, config) from a checkpoint written by save_weights; ValueError if unusable."""
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint {path!r} does not exist")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise ValueError(f"checkpoint {path!r} cannot be read: {error}") from None
    if not (isinstance(checkpoint, dict) and "model" in checkpoint and "config" in checkpoint
            and all(key in checkpoint["config"] for key in NETWORK_KEYS)):
        raise ValueError(f"checkpoint {path!r} lacks 'model' weights or a 'config' with "
                         f"{', '.join(NETWORK_KEYS)}")
    return checkpoint["model"], checkpoint["config"]


def check_compatible(saved, given, what):
    """ValueError if a flag given on the command line contradicts the saved settings."""
    for key in NETWORK_KEYS:
        if key in given and given[key] != saved[key]:
            raise ValueError(f"{what} was trained with --{key.replace('_', '-')} {saved[key]}, "
                             f"but --{key.replace('_', '-')} {given[key]} was given")


# ---------------------------------------------------------------------------------------------
# Training.
# ---------------------------------------------------------------------------------------------

METRICS = ("step", "episode", "episode_reward", "rolling_reward", "mean_q", "loss", "epsilon",
           "turns_completed", "laps", "steps_per_second")
# evaluations.csv: one row per greedy evaluation during training (the totals of drive_episodes)
EVALUATIONS = ("step", "mean_turns_completed", "episodes_with_a_lap", "laps", "crashes",
               "crashes_per_lap", "mean_speed")


class Run:
    """Everything a stopped run needs to continue exactly (see save_resume_state)."""

    def __init__(self, args, device):
        self.train_start = args.train_start
        self.env = make_env(args)
        frame_shape = self.env.observation_space.shape
        self.n_actions = self.env.action_space.n
        self.q_net = make_network(network_config(args), device)
        self.target_net = copy.deepcopy(self.q_net)
        self.optimizer = make_optimizer(args, self.q_net.parameters())
        self.replay = make_replay(args, frame_shape)
        self.rng = np.random.default_rng(args.seed)  # the agent's own draws (epsilon-greedy)
        self.stack = FrameStack(args.history)
        self.step = 0
        self.updates = 0
        self.episode = 0
        self.episode_reward = 0.0
        self.episode_losses, self.episode_qs = [], []
        self.rolling = collections.deque(maxlen=1000)  # rewards of the last 1,000 steps
        self.best_score = -float("inf")  # of the greedy evaluations: mean turns completed
        self.metrics_rows = 0
        self.evaluation_rows = 0
        self.info = {}
        # How the current episode began and what was done in it: enough to replay the env to
        # exactly where it is (same seed + same actions -> same states).
        self.episode_seed, self.episode_rng_state, self.episode_actions = None, None, []

    def start_options(self):
        return {"start_position": training_start_position(self.train_start, self.episode)}

    def start_episode(self, seed=None):
        """Reset the env (seeded for the first episode, then from its own np_random)."""
        self.episode_seed, self.episode_actions = seed, []
        self.episode_rng_state = copy.deepcopy(self.env.unwrapped.np_random.bit_generator.state)
        obs, self.info = self.env.reset(seed=seed, options=self.start_options())
        self.stack.reset(obs)
        self.replay.add(obs, 0, 0.0, False, episode_start=True)
        self.episode_reward = 0.0
        self.episode_losses, self.episode_qs = [], []

    def replay_episode(self):
        """Bring a fresh env back to the saved moment: restore np_random as it was when the
        episode began, reset, and repeat the episode's actions."""
        if self.episode_seed is None:
            self.env.unwrapped.np_random.bit_generator.state = self.episode_rng_state
        obs, self.info = self.env.reset(seed=self.episode_seed, options=self.start_options())
        self.stack.reset(obs)
        for action in self.episode_actions:
            obs, _, _, _, self.info = self.env.step(action)
            self.stack.push(obs)
        newest = (self.replay.num_added - 1) % self.replay.capacity
        if not np.array_equal(obs, self.replay.frames[newest]):
            raise RuntimeError("--resume: the env did not reproduce the saved episode (is it "
                               "deterministic for a seed and a sequence of actions?)")


def save_resume_state(path, run):
    """The full state, so a resumed run continues exactly where it stopped, even mid-episode:
    nets, optimizer, replay (the heap included; its frames as raw bytes after the pickle),
    counters, RNG states, and for the env how the current episode began plus its actions so far
    (replayed on resume: simpler and sturdier than pickling the env with its renderers)."""
    state = {name: getattr(run, name) for name in
             ("step", "updates", "episode", "episode_reward", "episode_losses", "episode_qs",
              "rolling", "best_score", "metrics_rows", "evaluation_rows", "rng", "episode_seed",
              "episode_rng_state", "episode_actions")}
    state.update(q_net=run.q_net.state_dict(), target_net=run.target_net.state_dict(),
                 optimizer=run.optimizer.state_dict(), replay=run.replay.state_dict(),
                 python_rng=random.getstate(), numpy_rng=np.random.get_state(),
                 torch_rng=torch.get_rng_state())

    def write(f):
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
        # then the stored frames as raw bytes: written from the array itself, never copied
        f.write(memoryview(run.replay.frames[:len(run.replay)]).cast("B"))

    atomic_write(path, write)


def load_resume_state(path, run):
    with open(path, "rb") as f:
        state = pickle.load(f)
        run.replay.load_state_dict(state.pop("replay"))
        frames = memoryview(run.replay.frames[:len(run.replay)]).cast("B")
        if f.readinto(frames) != frames.nbytes:
            raise RuntimeError(f"--resume: {path} is truncated")
    run.q_net.load_state_dict(state.pop("q_net"))
    run.target_net.load_state_dict(state.pop("target_net"))
    run.optimizer.load_state_dict(state.pop("optimizer"))
    random.setstate(state.pop("python_rng"))
    np.random.set_state(state.pop("numpy_rng"))
    torch.set_rng_state(state.pop("torch_rng"))
    for name, value in state.items():
        setattr(run, name, value)
    run.replay_episode()


def resume_args(args, given):
    """The settings of the run to resume; only RESUMABLE_KEYS may differ from its config.json."""
    if not os.path.isfile(os.path.join(args.resume, "resume.state")):
        raise ValueError(f"--resume {args.resume!r}: no resume.state in that folder")
    with open(os.path.join(args.resume, "config.json")) as f:
        saved = json.load(f)
    differ = sorted(set(saved) ^ {f.name for f in dataclasses.fields(Args)})
    if differ:
        raise ValueError(f"--resume {args.resume!r}: its config.json comes from another version "
                         f"of dqn_racer.py (settings {differ} differ); start a new run")
    for key, value in given.items():
        if key not in RESUMABLE_KEYS and value != saved[key]:
            raise ValueError(f"--resume: the run was started with --{key.replace('_', '-')} "
                             f"{saved[key]}; it cannot change to {value}")
    return Args(**{**saved, **{key: given[key] for key in RESUMABLE_KEYS if key in given}})


def open_run_dir(args):
    """runs/<name>/ with its config.json (kept as it is when resuming)."""
    if args.resume:
        return args, args.resume
    name = args.run_name or f"racer_s{args.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = os.path.join(args.runs_dir, name)
    os.makedirs(run_dir, exist_ok=True)
    args = dataclasses.replace(args, run_name=name)
    config = json.dumps(dataclasses.asdict(args), indent=2)
    atomic_write(os.path.join(run_dir, "config.json"), lambda f: f.write(config.encode()))
    return args, run_dir


def open_csv(path, header, keep_rows):
    """A CSV log (metrics.csv, evaluations.csv), cut back to the rows written before the state
    being resumed."""
    rows = []
    if keep_rows and os.path.isfile(path):
        with open(path, newline="") as f:
            rows = list(csv.reader(f))[1:keep_rows + 1]
    f = open(path, "w", newline="")
    writer = csv.writer(f)
    writer.writerow(header)
    writer.writerows(rows)
    return f, writer


def episode_row(run, epsilon, steps_per_second):
    """The metrics.csv row of the episode that just ended (loss and mean Q: averages over the
    episode's updates, empty before learning starts)."""
    def mean(values):
        return round(float(np.mean(values)), 6) if values else ""

    return {"step": run.step, "episode": run.episode,
            "episode_reward": round(run.episode_reward, 6),
            "rolling_reward": mean(run.rolling), "mean_q": mean(run.episode_qs),
            "loss": mean(run.episode_losses), "epsilon": round(epsilon, 6),
            "turns_completed": run.info["turns_completed"], "laps": run.info["lap"],
            "steps_per_second": round(steps_per_second, 1)}


def train(args):
    """The DQN training loop (Mnih et al. 2015, Algorithm 1) with the options of the paper."""
    start_clock = time.perf_counter()
    args, run_dir = open_run_dir(args)
    device = select_device(args.device)
    seed_everything(args.seed, device, args.threads)
    run = Run(args, device)
    resume_path = os.path.join(run_dir, "resume.state")
    if args.resume:
        load_resume_state(resume_path, run)
    else:
        run.start_episode(seed=args.seed)
    run.q_net.train()
    run.target_net.requires_grad_(False)
    metrics_file, metrics = open_csv(os.path.join(run_dir, "metrics.csv"), METRICS,
                                     run.metrics_rows)
    evaluations_file, evaluations = open_csv(os.path.join(run_dir, "evaluations.csv"),
                                             EVALUATIONS, run.evaluation_rows)
    writer = None
    if args.tensorboard:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(run_dir)

    def save_checkpoints():
        save_weights(os.path.join(run_dir, f"step_{run.step}.pt"), run.q_net, args, run.step)
        save_weights(os.path.join(run_dir, "last.pt"), run.q_net, args, run.step)
        save_resume_state(resume_path, run)

    # Ctrl-C only raises a flag; the loop stops between two steps and saves a consistent state.
    stop = []
    previous_handler = signal.signal(signal.SIGINT, lambda *_: stop.append(True))
    progress = tqdm(total=args.total_steps, initial=run.step, unit="step", dynamic_ncols=True,
                    disable=None)
    learning_clock = None  # (wall time, CPU time, step) when learning started, for steps/s
    last_clock = (time.perf_counter(), run.step)
    try:
        while run.step < args.total_steps and not stop:
            learning = run.step >= args.learning_starts
            if learning and learning_clock is None:
                learning_clock = (time.perf_counter(), time.process_time(), run.step)
            # epsilon-greedy; the first learning_starts steps are uniformly random (warm-up)
            epsilon = linear_epsilon(run.step, args.eps_start, args.eps_end, args.eps_decay_steps)
            explore = run.rng.random() < epsilon
            if not learning or explore:
                action = int(run.rng.integers(run.n_actions))
            else:
                action = int(q_values(run.q_net, run.stack.state(), device).argmax())

            obs, reward, terminated, truncated, run.info = run.env.step(action)
            run.episode_actions.append(action)
            run.replay.add(obs, action, reward, terminated, episode_start=False)
            run.stack.push(obs)
            run.episode_reward += reward
            run.rolling.append(reward)
            run.step += 1

            if learning and run.step % args.train_frequency == 0:
                beta = linear_beta(run.step, args.per_beta0, args.total_steps)
                batch = run.replay.sample(args.batch_size, beta)
                stats = learn(run.q_net, run.target_net, run.optimizer, batch, args, device)
                run.replay.update_priorities(batch.ids, stats.td_errors)
                run.episode_losses.append(stats.loss)
                run.episode_qs.append(stats.mean_q)
                run.updates += 1
                if run.updates % args.target_period == 0:
                    run.target_net.load_state_dict(run.q_net.state_dict())
            if args.prioritized and run.step % args.per_sort_every == 0:
                run.replay.heap.sort()

            if terminated or truncated:
                now = time.perf_counter()
                row = episode_row(run, epsilon, (run.step - last_clock[1]) / (now - last_clock[0]))
                last_clock = (now, run.step)
                metrics.writerow([row[name] for name in METRICS])
                metrics_file.flush()
                run.metrics_rows += 1
                if writer is not None:
                    for name in METRICS[2:]:
                        if row[name] != "":
                            writer.add_scalar(f"charts/{name}", row[name], run.step)
                progress.set_postfix(eps=f"{epsilon:.3f}", reward=f"{row['rolling_reward']:.3f}",
                                     episode=run.episode, refresh=False)
                run.episode += 1
                run.start_episode()
            progress.update(1)
            if learning and run.step % args.eval_every == 0:
                # best.pt: the weights that drove furthest greedily. Training rewards cannot
                # tell: they come with exploration and random starts, and greedy driving swings
                # a lot between weights a few thousand updates apart.
                total = greedy_evaluation(run.q_net, args, device)
                evaluations.writerow([run.step] + [total[name] for name in EVALUATIONS[1:]])
                evaluations_file.flush()
                run.evaluation_rows += 1
                if total["mean_turns_completed"] > run.best_score:
                    run.best_score = total["mean_turns_completed"]
                    save_weights(os.path.join(run_dir, "best.pt"), run.q_net, args, run.step)
            if run.step % args.checkpoint_every == 0:
                save_checkpoints()
        loop_end = (time.perf_counter(), time.process_time())
        if run.step % args.checkpoint_every != 0:
            save_checkpoints()
        if not os.path.isfile(os.path.join(run_dir, "best.pt")):  # too short for an evaluation
            save_weights(os.path.join(run_dir, "best.pt"), run.q_net, args, run.step)
        # still under the Ctrl-C flag: a Ctrl-C right at the end must not lose summary.json
        summary = {"run_dir": run_dir, "step": run.step, "updates": run.updates,
                   "episodes": run.episode, "interrupted": bool(stop)}
        if learning_clock is not None:
            steps = run.step - learning_clock[2]
            wall, cpu = loop_end[0] - learning_clock[0], loop_end[1] - learning_clock[1]
            summary["learning_steps_per_second"] = steps / max(wall, 1e-9)
            # CPU seconds of this process: less disturbed than wall time on a shared machine
            summary["learning_steps_per_cpu_second"] = steps / max(cpu, 1e-9)
        summary["wall_seconds"] = time.perf_counter() - start_clock
        summary["peak_rss_mb"] = peak_rss_mb()
        text = json.dumps(summary, indent=2)
        atomic_write(os.path.join(run_dir, "summary.json"), lambda f: f.write(text.encode()))
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        progress.close()
        metrics_file.close()
        evaluations_file.close()
    if writer is not None:
        writer.close()
    run.env.close()
    if stop:
        print(f"interrupted: saved the run at step {run.step}; continue with "
              f"python dqn_racer.py --resume {run_dir}")
    else:
        rss = summary["peak_rss_mb"]
        memory = "" if rss is None else f", peak memory {rss:.0f} MiB"
        print(f"trained {run.step} steps in {summary['wall_seconds'] / 60:.1f} min{memory}; "
              f"drive it: python dqn_racer.py --eval {os.path.join(run_dir, 'best.pt')}")
    return summary


def peak_rss_mb():
    """Peak resident memory of this process in MiB (None where the resource module is missing,
    as on Windows)."""
    try:
        import resource
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # bytes on macOS, KiB on Linux
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


# ---------------------------------------------------------------------------------------------
# Evaluation: greedy driving from random starts (the paper's generalisation test).
# ---------------------------------------------------------------------------------------------


def annotate(frame, qs, action, action_names):
    """The human view with the Q-values (if the policy has them) and the chosen action written
    on it (for the GIF)."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    top = image.height - 8 - 12 * len(action_names)  # bottom left, clear of the game's HUD
    draw.rectangle((4, top - 4, 170, image.height - 4), fill=(0, 0, 0))
    for i, name in enumerate(action_names):
        mark = ">" if i == action else " "
        value = f": {qs[i]:+.3f}" if qs is not None else ""
        draw.text((8, top + 12 * i), f"{mark} {name}{value}",
                  fill=(255, 255, 0) if i == action else (255, 255, 255))
    return image


def evaluate(args, weights):
    """Greedy driving with the checkpoint's weights (args holds its NETWORK_KEYS)."""
    device = select_device(args.device)
    seed_everything(args.seed, device, args.threads)
    q_net = make_network(network_config(args), device)
    q_net.load_state_dict(weights)
    q_net.eval()
    return drive_episodes(args, greedy_policy(q_net, device), args.eval)


def greedy_policy(q_net, device):
    """The policy argmax_a Q(s, a), with its Q-values, in drive_episodes' form."""
    def policy(state, env):
        qs = q_values(q_net, state, device)
        return int(qs.argmax()), qs

    return policy


def greedy_evaluation(q_net, args, device):
    """During training: drive_episodes with the online net on seeds args.eval_seed...; the totals.
    It uses its own env and seeds and draws from no global RNG, so the run goes on unchanged."""
    eval_args = dataclasses.replace(args, seed=args.eval_seed, json="", gif="")
    return drive_episodes(eval_args, greedy_policy(q_net, device), "training", quiet=True)["total"]


def drive_episodes(args, policy, label, quiet=False):
    """Drive args.episodes episodes from random starts (args.random_start_steps random actions
    first) until a crash or args.eval_laps laps; print and return per-episode and total results.

    policy(state, env) -> (action, Q-values or None); the same evaluation serves the trained
    agent, its evaluations during training and the baselines of experiments/baselines.py. label
    names the policy in the summary; quiet prints nothing.
    """
    env = make_env(args, render_mode="rgb_array" if args.gif else None, max_laps=args.eval_laps)
    action_names = env.unwrapped.action_names
    stack = FrameStack(args.history)
    episodes, gif_frames = [], []
    for episode in range(args.episodes):
        obs, info = env.reset(seed=args.seed + episode,
                              options={"random_start_steps": args.random_start_steps})
        stack.reset(obs)
        speeds, terminated, truncated = [], False, False
        while not (terminated or truncated):
            action, qs = policy(stack.state(), env)
            if args.gif and episode == 0 and len(gif_frames) < args.gif_steps:
                gif_frames.append(annotate(env.render(), qs, action, action_names))
            obs, _, terminated, truncated, info = env.step(action)
            stack.push(obs)
            speeds.append(info["speed"] / info["max_speed"])
        # what ended it: a car, a roadside sprite, leaving the road (|x| > x bound), or nothing
        crash = (info["collision"] or "off_road") if terminated else None
        episodes.append({"episode": episode, "turns_completed": int(info["turns_completed"]),
                         "laps": int(info["lap"]), "crashed": bool(terminated), "crash": crash,
                         "distance": float(info["distance"]), "steps": len(speeds),
                         "mean_speed": float(np.mean(speeds))})
        if not quiet:
            print("episode {episode}: turns {turns_completed}, laps {laps}, crash {crash}, "
                  "distance {distance:.0f}, mean speed {mean_speed:.3f} of max"
                  .format(**episodes[-1]))
    env.close()
    total = {"episodes": len(episodes),
             "turns_completed": sum(e["turns_completed"] for e in episodes),
             "mean_turns_completed": float(np.mean([e["turns_completed"] for e in episodes])),
             "laps": sum(e["laps"] for e in episodes),
             "episodes_with_a_lap": sum(e["laps"] >= 1 for e in episodes),
             "crashes": sum(e["crashed"] for e in episodes),
             "car_collisions": sum(e["crash"] == "car" for e in episodes),
             "sprite_collisions": sum(e["crash"] == "sprite" for e in episodes),
             "off_road": sum(e["crash"] == "off_road" for e in episodes),
             "distance": float(sum(e["distance"] for e in episodes)),
             "mean_speed": float(np.mean([e["mean_speed"] for e in episodes]))}
    # per lap length driven: every crash (each ends an episode), and collisions with cars alone
    laps_driven = max(total["distance"], 1.0) / env.unwrapped.track.length
    total["laps_driven"] = laps_driven
    total["crashes_per_lap"] = total["crashes"] / laps_driven
    total["car_collisions_per_lap"] = total["car_collisions"] / laps_driven
    if not quiet:
        print("total: turns {turns_completed} (mean {mean_turns_completed:.2f}), laps {laps}, "
              "a full lap in {episodes_with_a_lap}/{episodes} episodes, crashes {crashes}/"
              "{episodes} ({crashes_per_lap:.2f} per lap driven; cars {car_collisions}, sprites "
              "{sprite_collisions}, off road {off_road}), distance {distance:.0f}, mean speed "
              "{mean_speed:.3f} of max".format(**total))
    summary = {"checkpoint": label, "config": network_config(args), "seed": args.seed,
               "random_start_steps": args.random_start_steps, "eval_laps": args.eval_laps,
               "track": args.track, "track_seed": args.track_seed, "traffic": args.traffic,
               "sprites": args.sprites, "episodes": episodes, "total": total}
    if args.json:
        text = json.dumps(summary, indent=2)
        atomic_write(args.json, lambda f: f.write(text.encode()))
    if args.gif:
        # one agent step is 0.2 s of game time: 200 ms per frame plays in real time
        gif_frames[0].save(args.gif, save_all=True, append_images=gif_frames[1:], duration=200,
                           loop=0)
    return summary


def main(argv=None):
    """Parse and check the command line (bad input: a message and exit code 2), then run."""
    parser = build_parser()
    given = vars(parser.parse_args(argv))
    args = Args(**given)
    try:
        validate(args)
        if args.tensorboard:
            try:
                import torch.utils.tensorboard  # noqa: F401
            except ImportError:
                raise ValueError("--tensorboard needs the tensorboard package "
                                 "(pip install tensorboard)") from None
        if args.eval:
            weights, saved = load_weights(args.eval)
            check_compatible(saved, given, f"checkpoint {args.eval!r}")
            world = {key: value for key, value in saved.get("args", {}).items()
                     if key in WORLD_KEYS and key not in given}
            args = dataclasses.replace(args, **world, **{key: saved[key] for key in NETWORK_KEYS})
        elif args.resume:
            args = resume_args(args, given)
    except ValueError as error:
        parser.error(str(error))
    return evaluate(args, weights) if args.eval else train(args)


if __name__ == "__main__":
    main()
