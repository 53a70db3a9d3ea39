"""Drive the racer yourself with the arrow keys, through Gymnasium's own gymnasium.utils.play.

    python -m sim.play                                  # Racer-v0 at the game's own speed
    python -m sim.play RacerTraffic-v0 --max-laps 2 --record me.npz
    racer-play --track v4 --fps 10                      # the package's console command

Left and right steer, up accelerates, down brakes, no key coasts; Esc or closing the window
quits. The window shows the human view with the HUD (--render-width x --render-height, scaled by
--zoom), and its caption the lap being driven, the last and the best lap time. Every RacerEnv
argument is a flag (--track, --traffic, --sprites true, --start-position 0.5, ...) that overrides
the registered id's value; the action set is always "9" (the only one with every arrow-key
combination, the brake and "noop"). --fps is agent steps per second: the default 5 is the game's
own speed (one step is 0.2 s of game time), lower is easier. --record FILE.npz saves the session
(see Session.arrays) for experiments/compare_human.py.
Needs pygame: pip install "dqn-racer[play]".
"""
import argparse
import inspect
import json
import sys

import gymnasium as gym
import numpy as np

import sim  # noqa: F401  (registers the ids)
from sim.env import ACTION_SETS, PLAY_ACTION_SET, SECONDS_PER_STEP, RacerEnv, action_name
from sim.window import import_pygame, lap_caption

# RacerEnv arguments that play sets itself
FIXED_OPTIONS = {"action_set": PLAY_ACTION_SET, "render_mode": "rgb_array"}
NOT_FLAGS = set(FIXED_OPTIONS) | {"self", "reward_fn"}


class Session:
    """Everything a person did in one play session, one entry per agent step; pass `step` as
    gymnasium.utils.play's callback. Episodes follow each other (play resets after each end)."""

    PER_STEP = ("lap", "turns_completed", "distance", "speed", "x", "lap_time")

    def __init__(self):
        self.frames, self.actions, self.rewards = [], [], []
        self.terminated, self.truncated, self.episode = [], [], []
        self.per_step = {key: [] for key in self.PER_STEP}
        self.lap_times, self.lap_episode = [], []  # every completed lap (s of game time)
        self.episodes = 0  # episodes ended so far
        self.last_info = None

    def step(self, obs_before, obs, action, reward, terminated, truncated, info):
        """Record one step (gymnasium.utils.play's callback signature)."""
        laps_before = self.last_info["lap"] if self.last_info is not None else 0
        if info["lap"] > laps_before:
            self.lap_times.append(info["last_lap_time"])
            self.lap_episode.append(self.episodes)
        self.frames.append(obs)
        self.actions.append(int(action))
        self.rewards.append(float(reward))
        self.terminated.append(bool(terminated))
        self.truncated.append(bool(truncated))
        self.episode.append(self.episodes)
        for key in self.PER_STEP:
            self.per_step[key].append(info[key])
        self.last_info = None if terminated or truncated else info
        self.episodes += bool(terminated or truncated)

    def best_lap_time(self):
        return min(self.lap_times) if self.lap_times else None

    def arrays(self):
        """The recording as arrays for np.savez: frames (T, H, W, C) uint8, the observations after
        each step (what the agent sees); actions (T,) in the "9" set (action_names holds their
        names); rewards; terminated and truncated; episode (T,) the episode of each step;
        lap, turns_completed, distance (world units), speed (world units/s), x (road
        half-widths) and lap_time (s) from each step's info; lap_times (L,) every completed lap
        in s of game time, lap_episode (L,) its episode; seconds_per_step (0.2)."""
        arrays = {
            "frames": np.array(self.frames, dtype=np.uint8),
            "actions": np.array(self.actions, dtype=np.int64),
            "action_names": np.array([action_name(keys) for keys in ACTION_SETS[PLAY_ACTION_SET]]),
            "rewards": np.array(self.rewards, dtype=np.float64),
            "terminated": np.array(self.terminated, dtype=bool),
            "truncated": np.array(self.truncated, dtype=bool),
            "episode": np.array(self.episode, dtype=np.int64),
            "lap_times": np.array(self.lap_times, dtype=np.float64),
            "lap_episode": np.array(self.lap_episode, dtype=np.int64),
            "seconds_per_step": np.float64(SECONDS_PER_STEP),
        }
        for key, values in self.per_step.items():
            arrays[key] = np.array(values, dtype=np.int64 if key in ("lap", "turns_completed")
                                   else np.float64)
        return arrays


def make_play_env(env_id="Racer-v0", **options):
    """gym.make(env_id) with `options` and what play needs: the "9" action set, rgb_array."""
    spec = gym.spec(env_id)  # a gymnasium error naming the id if it is not registered
    if spec.entry_point != "sim.env:RacerEnv":
        raise ValueError(f"{env_id} is not a racer environment (its entry point is "
                         f"{spec.entry_point!r}); choose one of Racer-v0, RacerTraffic-v0")
    fixed = set(options) & set(FIXED_OPTIONS)
    if fixed:
        raise ValueError(f"play sets {sorted(fixed)} itself: {FIXED_OPTIONS}")
    return gym.make(env_id, **options, **FIXED_OPTIONS)


def play(env, fps=None, zoom=None, seed=None, callback=None):
    """Let a person drive `env` (from make_play_env) until the window closes; the Session.
    `callback` (play's signature) runs after the session has recorded each step."""
    pygame = import_pygame()
    from gymnasium.utils import play as gymnasium_play  # imports pygame, switches matplotlib
    racer = env.unwrapped
    if racer.action_keys != ACTION_SETS[PLAY_ACTION_SET]:
        raise ValueError(f'play needs action_set "{PLAY_ACTION_SET}" (make_play_env sets it)')
    session = Session()

    def on_step(*transition):
        session.step(*transition)
        pygame.display.set_caption(lap_caption(transition[-1], session.best_lap_time()))
        if callback is not None:
            callback(*transition)

    gymnasium_play.play(env, fps=fps or env.metadata["render_fps"], zoom=zoom, seed=seed,
                        noop=racer.action_names.index("noop"), callback=on_step)
    return session


def _option_value(text):
    """A flag's value as RacerEnv takes it: none, true/false, an int, a float, else the text."""
    words = {"none": None, "true": True, "false": False}
    if text.lower() in words:
        return words[text.lower()]
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def build_parser():
    parser = argparse.ArgumentParser(
        prog="racer-play", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 2)[2])
    parser.add_argument("env_id", nargs="?", default="Racer-v0",
                        help="a registered racer id (default Racer-v0)")
    parser.add_argument("--fps", type=int, default=None,
                        help="agent steps per second (default 5: the game's own speed)")
    parser.add_argument("--zoom", type=float, default=None, help="scale the window by this")
    parser.add_argument("--seed", type=int, default=None, help="seed of every reset")
    parser.add_argument("--record", metavar="FILE.npz", default=None,
                        help="save the session's frames, actions, rewards and lap times")
    options = parser.add_argument_group("RacerEnv arguments (default: the registered id's)")
    for name, parameter in inspect.signature(RacerEnv.__init__).parameters.items():
        if name not in NOT_FLAGS:
            options.add_argument(f"--{name.replace('_', '-')}", dest=name, type=_option_value,
                                 default=argparse.SUPPRESS, metavar="VALUE",
                                 help=f"(RacerEnv's default {parameter.default!r})")
    return parser


def main(argv=None):
    parser = build_parser()
    args = vars(parser.parse_args(argv))
    env_id, fps, zoom, seed, record = (args.pop(key) for key in
                                       ("env_id", "fps", "zoom", "seed", "record"))
    try:
        env = make_play_env(env_id, **args)
    except (ValueError, gym.error.Error) as error:
        parser.error(str(error))
    session = play(env, fps=fps, zoom=zoom, seed=seed)
    env.close()
    laps = ", ".join(f"{seconds:.1f} s" for seconds in session.lap_times) or "none"
    print(f"{len(session.actions)} steps, {session.episodes} episodes ended; laps: {laps}")
    if record is not None:
        np.savez_compressed(record, env_id=env_id, env_options=json.dumps(args),
                            **session.arrays())
        print(f"recorded to {record}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
