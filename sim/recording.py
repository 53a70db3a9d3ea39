"""The episodes file: recorded driving, one format for a person at the keys and for any driver.

Written by `python -m sim.play --record FILE` (and experiments/record_with_keys.py, which
presses its keys) and by `experiments/baselines.py --policy P --record FILE`; read by a
trainer's demonstrations (load_demonstrations) and experiments/compare_human.py.

Per episode it holds the observation after the reset and after every step, so every transition
is complete: frames[t] -> frames[t + 1] by actions[t], with rewards[t], terminated[t] and
truncated[t]. The frames are single observations: the history (frame stacking) is the
trainer's choice, so one file serves any --history. Beside them: each frame's telemetry from
the env's info (lap, lap_time, ...; compare_human's lap times), each episode's reset (seed,
options and, for a reset without a seed, the state of the env's generator), so an episode
replays to the same frames (replay), and the env's settings (env_settings: the RacerEnv
arguments). An episode may end with neither flag set: the recording stopped there (the window
was closed, Ctrl-C).

The container is an .npz archive read with allow_pickle=False: plain arrays and JSON text, a
format version, and the SHA-256 of the content, so a damaged, truncated or foreign file is
refused in one line naming it (RecordingError, a ValueError). Writing goes to a temporary
file renamed over the path: never half a file.
"""
import dataclasses
import hashlib
import json
import os
import tempfile
import zipfile

import gymnasium as gym
import numpy as np

from sim.env import ACTION_SETS, RacerEnv
from sim.rewards import REWARDS

FORMAT = "dqn-racer episodes"
VERSION = 1
# the settings that change what a frame, an action or a reward means: a file recorded with
# other values is refused (check_settings), named in these words, first difference first
MATCHED_SETTINGS = {
    "obs_mode": "observation mode", "obs_width": "observation width",
    "obs_height": "observation height", "action_set": "action set", "track": "track",
    "track_seed": "track seed", "traffic": "traffic", "sprites": "sprites", "reward": "reward",
    "reward_reduce": "reward reduction", "x_bound": "x bound",
}
# recorded too (they rebuild the env for replay) but not matched: where episodes start and end
START_SETTINGS = ("max_steps", "max_laps", "random_start_steps", "start_position", "start_x",
                  "start_speed")
# each frame's telemetry, from the info of the reset or step that produced it
TELEMETRY = {"lap": np.int64, "lap_time": np.float64, "last_lap_time": np.float64,
             "turns_completed": np.int64, "distance": np.float64, "speed": np.float64,
             "x": np.float64, "segment": np.int64}
STEP_ARRAYS = {"actions": np.int64, "rewards": np.float64, "terminated": bool,
               "truncated": bool}


class RecordingError(ValueError):
    """An episodes file that cannot be used; the message names the file."""


@dataclasses.dataclass
class Episode:
    """One recorded episode of T steps."""

    frames: np.ndarray      # (T + 1, H, W, C) uint8: the reset's observation, then each step's
    actions: np.ndarray     # (T,) int64, in the recorded action set
    rewards: np.ndarray     # (T,) float64
    terminated: np.ndarray  # (T,) bool
    truncated: np.ndarray   # (T,) bool
    telemetry: dict         # name in TELEMETRY -> (T + 1,): the info of each frame
    reset: dict             # {"seed": int or None, "options": dict, "rng_state": dict or None}

    @property
    def steps(self):
        return len(self.actions)

    def lap_times(self):
        """Every lap completed in the episode, in s of game time."""
        return lap_times(self.telemetry["lap"], self.telemetry["last_lap_time"])


def lap_times(lap, last_lap_time):
    """The laps completed along a sequence of infos: last_lap_time wherever lap went up."""
    lap, last_lap_time = np.asarray(lap), np.asarray(last_lap_time)
    return last_lap_time[1:][np.diff(lap) > 0].tolist()


def _plain(value):
    """numpy scalars as Python values (JSON writes those)."""
    return value.item() if isinstance(value, np.generic) else value


def env_settings(env):
    """The RacerEnv arguments `env` (any wrapper of a RacerEnv) was made with, as a dict of
    plain values: MATCHED_SETTINGS and START_SETTINGS; ValueError for a custom reward_fn (its
    rewards have no name to record)."""
    racer = env.unwrapped
    if not isinstance(racer, RacerEnv):
        raise ValueError(f"only a RacerEnv can be recorded, not {type(racer).__name__}")
    rewards = [name for name, function in REWARDS.items() if function is racer.reward_fn]
    if not rewards:
        raise ValueError("a custom reward_fn cannot be recorded: its rewards have no name")
    track, _, seed = racer.track.name.partition("-")  # "random-3": the random layout of seed 3
    settings = {
        "obs_mode": racer.obs_mode, "obs_width": racer.obs_width,
        "obs_height": racer.obs_height,
        "action_set": next(name for name, keys in ACTION_SETS.items()
                           if keys == racer.action_keys),
        "track": track, "track_seed": int(seed) if seed else None, "traffic": racer.n_cars,
        "sprites": racer.sprites, "reward": rewards[0], "reward_reduce": racer.reward_reduce,
        "x_bound": racer.x_bound,
    }
    settings.update({name: _plain(getattr(racer, name)) for name in START_SETTINGS})
    return settings


def check_settings(recorded, wanted, path):
    """RecordingError naming `path` and the first of MATCHED_SETTINGS whose recorded value
    differs from the wanted one (e.g. "me.npz was recorded with action set 9, the run uses
    3"); both are env_settings dicts."""
    for name, words in MATCHED_SETTINGS.items():
        if recorded.get(name) != wanted.get(name):
            raise RecordingError(f"{path} was recorded with {words} {recorded.get(name)}, the "
                                 f"run uses {wanted.get(name)}")


class RecordEpisodes(gym.Wrapper):
    """Records every episode driven through it: the reset (seed, options, generator state) and
    its observation, then each step's observation, action, reward, flags and telemetry.
    episodes() gives them, settings the env's (save_episodes writes both)."""

    def __init__(self, env):
        super().__init__(env)
        self.settings = env_settings(env)  # a custom reward is refused now, not at the end
        self.lap_times = []  # every lap completed so far, in s of game time (a running count)
        self._episodes = []  # per reset: (reset, first frame, first telemetry, steps)

    def reset(self, *, seed=None, options=None):
        racer = self.env.unwrapped
        # without a seed the reset draws from the generator as the last episode left it
        rng_state = racer.np_random.bit_generator.state if seed is None else None
        obs, info = self.env.reset(seed=seed, options=options)
        reset = {"seed": _plain(seed), "rng_state": rng_state,
                 "options": {key: _plain(value) for key, value in (options or {}).items()}}
        self._episodes.append((reset, obs, _telemetry(info), []))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self._episodes:
            steps = self._episodes[-1][3]
            before = steps[-1][-1] if steps else self._episodes[-1][2]
            # one append: an interrupt (Ctrl-C) leaves the step recorded whole or not at all
            steps.append((obs, int(action), float(reward), bool(terminated), bool(truncated),
                          _telemetry(info)))
            self.lap_times += lap_times([before["lap"], info["lap"]],
                                        [before["last_lap_time"], info["last_lap_time"]])
        return obs, reward, terminated, truncated, info

    def episodes(self):
        """The recorded episodes with at least one step, as Episodes."""
        return [_episode(*record) for record in self._episodes if record[3]]


def _telemetry(info):
    return {name: info[name] for name in TELEMETRY}


def _episode(reset, first_frame, first_telemetry, steps):
    obs, actions, rewards, terminated, truncated, telemetry = zip(*steps)
    telemetry = (first_telemetry, *telemetry)
    return Episode(
        frames=np.stack([first_frame, *obs]), reset=reset,
        **{name: np.array(values, dtype=STEP_ARRAYS[name]) for name, values in
           zip(STEP_ARRAYS, (actions, rewards, terminated, truncated))},
        telemetry={name: np.array([t[name] for t in telemetry], dtype=kind)
                   for name, kind in TELEMETRY.items()})


def replay(settings, episode):
    """The episode driven again: a RacerEnv(**settings) reset with the episode's seed, options
    and generator state, then stepped with its actions; the Episode recorded on the way. The env
    is deterministic for a seed and actions, so it equals `episode`."""
    recorder = RecordEpisodes(RacerEnv(**settings))
    if episode.reset["seed"] is None:
        recorder.unwrapped.np_random.bit_generator.state = episode.reset["rng_state"]
    recorder.reset(seed=episode.reset["seed"], options=episode.reset["options"])
    for action in episode.actions:
        recorder.step(int(action))
    recorder.close()
    (replayed,) = recorder.episodes()
    return replayed


def _checksum(arrays):
    """SHA-256 of every array but "sha256": names, dtypes, shapes and bytes."""
    sha = hashlib.sha256()
    for name in sorted(arrays):
        if name != "sha256":
            array = np.ascontiguousarray(arrays[name])
            sha.update(f"{name}:{array.dtype.str}{array.shape};".encode())
            sha.update(memoryview(array).cast("B"))
    return sha.hexdigest()


def check_destination(path):
    """ValueError unless a file can be written at `path`: before a session, not after it."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"cannot record to {path}: no folder {folder}")
    if os.path.isdir(path):
        raise ValueError(f"cannot record to {path}: it is a folder")


def save_episodes(path, episodes, settings):
    """Write `episodes` (Episodes) recorded with `settings` (env_settings) to `path`: a
    compressed .npz, written to a temporary file that is then renamed over `path`."""
    if not episodes:
        raise ValueError(f"no episode to save to {path}: none has a step")
    for number, episode in enumerate(episodes):
        if len(episode.frames) != episode.steps + 1 or episode.frames.dtype != np.uint8:
            raise ValueError(f"episode {number} has {len(episode.frames)} frames of "
                             f"{episode.frames.dtype} for {episode.steps} steps; an episode "
                             f"holds steps + 1 uint8 frames (the reset's first)")
    arrays = {
        "format": np.array(FORMAT), "version": np.array(VERSION),
        "settings": np.array(json.dumps(settings)),
        "resets": np.array(json.dumps([episode.reset for episode in episodes])),
        "steps": np.array([episode.steps for episode in episodes], dtype=np.int64),
        "frames": np.concatenate([episode.frames for episode in episodes]),
    }
    for name, kind in STEP_ARRAYS.items():
        arrays[name] = np.concatenate([getattr(episode, name) for episode in episodes]
                                      ).astype(kind)
    for name, kind in TELEMETRY.items():
        arrays["telemetry_" + name] = np.concatenate(
            [episode.telemetry[name] for episode in episodes]).astype(kind)
    arrays["sha256"] = np.array(_checksum(arrays))
    folder = os.path.dirname(os.path.abspath(path))
    handle, temporary = tempfile.mkstemp(dir=folder, prefix=".recording-", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            np.savez_compressed(file, **arrays)
            file.flush()
            os.fsync(file.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)  # mkstemp made it private; a file is not
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.remove(temporary)
        raise


def _read_arrays(path):
    """Every array of the archive at `path`, or a RecordingError saying why not."""
    if not os.path.isfile(path):
        raise RecordingError(f"{path} does not exist" if not os.path.exists(path)
                             else f"{path} is not a file")
    if not zipfile.is_zipfile(path):
        raise RecordingError(f"{path} is not an episodes file (not an .npz archive; damaged, "
                             f"truncated or something else)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {name: archive[name] for name in archive.files}
    except Exception as error:  # a damaged archive raises many types; none may escape
        if isinstance(error, ValueError) and "allow_pickle" in str(error):
            raise RecordingError(f"{path} is refused: it holds a pickled object, which an "
                                 f"episodes file never does") from None
        words = " ".join(str(error).split())  # one line
        raise RecordingError(f"{path} is damaged or truncated ({type(error).__name__}: "
                             f"{words})") from None


def load_episodes(path):
    """(episodes, settings) from an episodes file: a list of Episodes (views into the file's
    arrays) and the env_settings dict they were recorded with. RecordingError naming the file
    if it is missing, damaged, truncated, of another format or version, or holds a pickle."""
    arrays = _read_arrays(path)
    if "format" not in arrays or str(arrays["format"]) != FORMAT:
        raise RecordingError(f"{path} is not an episodes file (no format {FORMAT!r}; a "
                             f"recording of an older sim.play? record it again)")
    if "version" not in arrays or int(arrays["version"]) != VERSION:
        raise RecordingError(f"{path} is episodes format version {arrays.get('version')}; this "
                             f"code reads version {VERSION}")
    names = ("settings", "resets", "steps", "frames", *STEP_ARRAYS,
             *("telemetry_" + name for name in TELEMETRY), "sha256")
    missing = [name for name in names if name not in arrays]
    if missing:
        raise RecordingError(f"{path} is damaged: it has no {', '.join(missing)}")
    if str(arrays["sha256"]) != _checksum(arrays):
        raise RecordingError(f"{path} is damaged: its checksum does not match its content")
    steps, resets = arrays["steps"], json.loads(str(arrays["resets"]))
    step_starts = np.concatenate([[0], np.cumsum(steps)])
    frame_starts = step_starts + np.arange(len(steps) + 1)  # one more frame per episode
    if (len(resets) != len(steps)
            or any(len(arrays[name]) != step_starts[-1] for name in STEP_ARRAYS)
            or any(len(arrays[name]) != frame_starts[-1] for name in
                   ("frames", *("telemetry_" + name for name in TELEMETRY)))):
        raise RecordingError(f"{path} is inconsistent: its arrays do not hold {len(steps)} "
                             f"episodes of {steps.tolist()} steps")
    episodes = []
    for number, reset in enumerate(resets):
        step_span = slice(step_starts[number], step_starts[number + 1])
        frame_span = slice(frame_starts[number], frame_starts[number + 1])
        episodes.append(Episode(
            frames=arrays["frames"][frame_span], reset=reset,
            **{name: arrays[name][step_span] for name in STEP_ARRAYS},
            telemetry={name: arrays["telemetry_" + name][frame_span] for name in TELEMETRY}))
    return episodes, json.loads(str(arrays["settings"]))


def load_demonstrations(path, wanted_settings):
    """The Episodes of `path` after check_settings against `wanted_settings` (env_settings of
    the trainer's env): a file recorded with other settings is refused in one line."""
    episodes, settings = load_episodes(path)
    check_settings(settings, wanted_settings, path)
    return episodes
