"""RacerEnv: JavaScript Racer as a Gymnasium environment, stepped like the cs231n-project browser.

Deviations from JavaScript Racer / the cs231n-project environment:
- No browser: the frame is rendered straight at the observation size (never 480x360 shrunk),
  so it is not the browser's bilinear downscale, and there is no blank first frame and no
  one-step frame lag (spec B2's likely capture bug).
- The terminal test also fires on roadside-sprite collisions (the fork's flag only covered cars;
  with the default x_bound 0.8 a sprite can only be hit beyond |x| > 1, after going off road).
- Episodes can be truncated (max_steps, max_laps); the original ran until a crash.
- Reset rebuilds sprites and cars from the env's np_random instead of reloading the page; the
  road geometry is built once per env. Like the page's first post, reset plays 5 frames with
  the throttle held before the first observation; the agent's first action then covers the
  usual 4 frames (the page's first post covered those 5 frames with no choice of action).
- "random" tracks with track_seed=None use seed 0, so every env gets the same layout.
"""
import bisect

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim import physics
from sim.physics import PlayerState, make_traffic
from sim.render import Renderer, to_gray
from sim.rewards import REWARDS, in_lane, lane
from sim.track import MAX_SPEED, PLAYER_Z, SEGMENT_LENGTH, TRACK_NAMES, make_track, random_track, with_sprites

SUB_FRAMES = 4           # rendered frames per agent step (the page's action repeat)
PHYSICS_PER_FRAME = 3    # 0.05 s per frame at 60 Hz
START_FRAMES = 5         # the first post of an episode covered 5 frames (spec B2)
START_KEYS = (False, False, True, False)  # keyFaster starts true
OBS_MODES = ("rgb", "gray")


def _action_table(keep):
    """Key combinations in spec B10's order: nest left, right, faster, slower, True first."""
    table = []
    for left in (True, False):
        for right in (True, False):
            for faster in (True, False):
                for slower in (True, False):
                    keys = (left, right, faster, slower)
                    if not (left and right) and not (faster and slower) and keep(*keys):
                        table.append(keys)
    return tuple(table)


ACTION_SETS = {
    "3": _action_table(lambda left, right, faster, slower: faster),
    "5": _action_table(lambda left, right, faster, slower: not slower and (faster or left or right)),
    "6": _action_table(lambda left, right, faster, slower: not slower),
    "9": _action_table(lambda left, right, faster, slower: True),
}


def action_name(keys):
    words = [name for name, held in zip(("left", "right", "faster", "slower"), keys) if held]
    return "+".join(words) or "noop"


def _check_positive_int(name, value, allow_none=False, allow_zero=False):
    if value is None and allow_none:
        return
    if (not isinstance(value, (int, np.integer)) or isinstance(value, bool)
            or value < 0 or (value == 0 and not allow_zero)):
        kind = "a non-negative" if allow_zero else "a positive"
        raise ValueError(f"{name} must be {kind} integer{' or None' if allow_none else ''}, "
                         f"got {value!r}")


def _check_start_position(value):
    if isinstance(value, str) and value == "random":
        return
    if (not isinstance(value, (int, float, np.floating)) or isinstance(value, bool)
            or not 0 <= value < 1):
        raise ValueError(f"start_position must be 'random' or a fraction of the lap in [0, 1), "
                         f"got {value!r}")


class RacerEnv(gym.Env):
    """JavaScript Racer (pseudo-3D, OutRun-style) driven from pixels, as in the CS231n paper.

    ## Description
    A numpy port of javascript-racer (sim.track, sim.physics) stepped like the cs231n-project
    browser: one agent step holds the chosen keys for 4 rendered frames of 3 physics updates
    (1/60 s each), i.e. 0.2 s of game time. "Racer-v0" is the paper's final setting (v2 track:
    curves only, no cars); "RacerTraffic-v0" is v4 with hills, roadside sprites and 200 cars.

    ## Action Space
    Discrete. action_set "3" (default, the paper's HEAD): 0 faster+left, 1 faster+right,
    2 faster. "9": 0 left+faster, 1 left+slower, 2 left, 3 right+faster, 4 right+slower,
    5 right, 6 faster, 7 slower, 8 noop ("6" and "5" are the code's other sets).
    `action_names` and `action_keys` ((left, right, faster, slower) tuples) describe them.

    ## Observation Space
    Box(0, 255, (obs_height, obs_width, 3), uint8) RGB, or (obs_height, obs_width, 1) luminance
    with obs_mode="gray": the game's view without HUD after the last frame of the step,
    rendered straight at that size.

    ## Rewards
    The mean (reward_reduce="mean", the paper) or sum over the step's frames of a per-frame
    reward from sim.rewards: "R2" (default; paper eq. 9: -1 collision, -0.8 off road, -1
    stopped, else S in lane, 0.8 S out of lane), "R1" (eq. 8), "rishi-1", "position", or any
    reward_fn(telemetry) -> float. On a terminal step the reward is the terminal frame's alone.

    ## Starting State
    Position 0 (the start line), speed 0, x 0, with the throttle held for 5 frames (the page's
    first post), then random_start_steps uniformly random actions from np_random.
    start_position="random" instead starts at the beginning of a segment drawn uniformly from
    np_random (also at speed 0; for training on every part of the lap, "exploring starts"),
    and a number in [0, 1) starts at that fraction of the lap. turns_completed counts the curve
    sections passed since the start; lap counts crossings of the start line. With sprites and
    traffic, roadside sprites and cars are re-drawn from np_random at every reset.

    ## Episode End
    Terminated after the frame on which the car hits a car or a roadside sprite or |x| > x_bound
    (the remaining frames of the step are not played). Truncated after max_steps agent steps or
    max_laps completed laps (both off by default). Standing still is penalised, not terminal.

    ## Arguments
    track ("v2", "v4", "straight", "easy", "random"), track_seed (layout of "random"; None = 0),
    traffic (number of cars), sprites (v4 roadside sprites), obs_mode ("rgb"/"gray"),
    obs_width, obs_height, action_set, reward, reward_fn, reward_reduce ("mean"/"sum"),
    x_bound (terminal |x|, road edge = 1), max_steps, max_laps, random_start_steps,
    start_position (0.0 = the start line, a fraction of the lap, or "random"; also a reset
    option, like random_start_steps), render_mode (None or "rgb_array": render() gives the
    render_height x render_width human view with HUD).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, track="v2", track_seed=None, traffic=0, sprites=False,
                 obs_mode="rgb", obs_width=84, obs_height=84,
                 action_set="3", reward="R2", reward_fn=None, reward_reduce="mean",
                 x_bound=0.8, max_steps=None, max_laps=None, random_start_steps=0,
                 start_position=0.0, render_mode=None, render_width=480, render_height=360):
        if track not in TRACK_NAMES:
            raise ValueError(f"unknown track {track!r}; expected one of {TRACK_NAMES}")
        if obs_mode not in OBS_MODES:
            raise ValueError(f"unknown obs_mode {obs_mode!r}; expected one of {OBS_MODES}")
        if action_set not in ACTION_SETS:
            raise ValueError(f"unknown action_set {action_set!r}; expected one of "
                             f"{tuple(ACTION_SETS)}")
        if reward_fn is None and reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; expected one of {tuple(REWARDS)}")
        if reward_fn is not None and not callable(reward_fn):
            raise ValueError(f"reward_fn must be callable, got {reward_fn!r}")
        if reward_reduce not in ("mean", "sum"):
            raise ValueError(f"unknown reward_reduce {reward_reduce!r}; expected 'mean' or 'sum'")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"unknown render_mode {render_mode!r}; expected None or 'rgb_array'")
        if not isinstance(x_bound, (int, float)) or isinstance(x_bound, bool) or not x_bound > 0:
            raise ValueError(f"x_bound must be a positive number, got {x_bound!r}")
        for name, value in (("obs_width", obs_width), ("obs_height", obs_height),
                            ("render_width", render_width), ("render_height", render_height)):
            _check_positive_int(name, value)
        _check_positive_int("traffic", traffic, allow_zero=True)
        _check_positive_int("track_seed", track_seed, allow_none=True, allow_zero=True)
        _check_positive_int("max_steps", max_steps, allow_none=True)
        _check_positive_int("max_laps", max_laps, allow_none=True)
        _check_positive_int("random_start_steps", random_start_steps, allow_zero=True)
        _check_start_position(start_position)

        self.road = (random_track(0 if track_seed is None else track_seed) if track == "random"
                     else make_track(track))
        self.track = self.road
        self.n_cars = int(traffic)
        self.sprites = bool(sprites)
        self.obs_mode = obs_mode
        self.obs_width, self.obs_height = int(obs_width), int(obs_height)
        self.render_width, self.render_height = int(render_width), int(render_height)
        self.action_keys = ACTION_SETS[action_set]
        self.action_names = tuple(action_name(keys) for keys in self.action_keys)
        self.reward_fn = reward_fn if reward_fn is not None else REWARDS[reward]
        self.reward_reduce = reward_reduce
        self.x_bound = float(x_bound)
        self.max_steps = max_steps
        self.max_laps = max_laps
        self.random_start_steps = int(random_start_steps)
        self.start_position = start_position
        self.render_mode = render_mode

        self.action_space = spaces.Discrete(len(self.action_keys))
        channels = 3 if obs_mode == "rgb" else 1
        self.observation_space = spaces.Box(0, 255, (self.obs_height, self.obs_width, channels),
                                            np.uint8)
        self._section_ends = [first + count for first, count, _ in self.road.sections]
        self._obs_renderer = self._human_renderer = None
        self.player = PlayerState()
        self.traffic = None

    # --- Gymnasium API ---
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        random_start_steps = options.get("random_start_steps", self.random_start_steps)
        _check_positive_int("random_start_steps", random_start_steps, allow_zero=True)
        start_position = options.get("start_position", self.start_position)
        _check_start_position(start_position)
        if self.sprites:
            self.track = with_sprites(self.road, self.np_random)
            for renderer in (self._obs_renderer, self._human_renderer):
                if renderer is not None:  # same road: keep its prepared arrays
                    renderer.set_sprites(self.track)
        for _ in range(100):
            if self._start_episode(random_start_steps, start_position):
                break
        else:
            raise RuntimeError(f"random_start_steps={random_start_steps} ended the episode in "
                               f"100 fresh starts in a row")
        return self._observation(), self._info(self._telemetry)

    def step(self, action):
        if not (type(action) is int and 0 <= action < self.action_space.n  # the usual case
                or self.action_space.contains(action)):
            raise ValueError(f"action {action!r} is not in the action space {self.action_space}")
        obs, reward, terminated, info = self._play(self.action_keys[int(action)])
        self.steps += 1
        truncated = not terminated and (
            (self.max_steps is not None and self.steps >= self.max_steps)
            or (self.max_laps is not None and self.player.lap >= self.max_laps))
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._human_renderer is None:
            self._human_renderer = self._make_renderer(self.render_width, self.render_height,
                                                       human=True)
        return self._human_renderer.render(self.player, self.traffic)

    # --- internals ---
    def _start_episode(self, random_start_steps, start_position):
        """Set up a fresh episode; False if the random start ended it."""
        if start_position == "random":
            start_position = self.np_random.integers(self.track.n_segments) / self.track.n_segments
        self.player = PlayerState(position=start_position * self.track.length)
        self.traffic = (make_traffic(self.track, self.np_random, self.n_cars)
                        if self.n_cars else None)
        self.steps = 0
        self._wraps = 0
        self._turns = 0
        self._turns_before_start = self._turns_passed(self._player_segment())
        for _ in range(START_FRAMES):
            self._frame(START_KEYS)
        self._telemetry = self._frame_telemetry(None)
        for action in self.np_random.integers(0, self.action_space.n, random_start_steps):
            terminated = self._play(self.action_keys[int(action)], render=False)[2]
            if terminated:
                return False
        return True

    def _frame(self, keys):
        """Three physics updates; the first collision among them, if any."""
        collision = None
        step, track, player, traffic = physics.step, self.track, self.player, self.traffic
        half_lap = track.length / 2
        for _ in range(PHYSICS_PER_FRAME):
            previous = player.position
            hit = step(track, player, traffic, keys)
            collision = collision or hit
            if player.position < previous - half_lap:  # crossed the start line
                self._wraps += 1
            elif player.position > previous + half_lap:  # a collision put it back across
                self._wraps -= 1
        return collision

    def _play(self, keys, render=True):
        """One agent step of SUB_FRAMES frames: (obs, reward, terminated, info)."""
        rewards = []
        terminated = False
        for _ in range(SUB_FRAMES):
            telemetry = self._frame_telemetry(self._frame(keys))
            reward = float(self.reward_fn(telemetry))
            if telemetry["collision"] or telemetry["off_road"]:
                terminated = True
                rewards = [reward]  # the terminal frame's reward alone (spec B9)
                break
            rewards.append(reward)
        self._telemetry = telemetry
        reward = sum(rewards) if self.reward_reduce == "sum" else sum(rewards) / len(rewards)
        obs = self._observation() if render else None
        return obs, reward, terminated, self._info(telemetry)

    def _frame_telemetry(self, collision):
        p = self.player
        off_road = abs(p.x) > self.x_bound
        return {
            "speed": p.speed,
            "max_speed": MAX_SPEED,
            "x": p.x,
            "collision": collision,
            "off_road": off_road,
            "in_lane": in_lane(p.x),
            "lane": lane(p.x, off_road),
            "progress": p.position / self.track.length,
        }

    def _player_segment(self):
        """The player's segment counted from the start line, laps included (not wrapped)."""
        return int((self._wraps * self.track.length + self.player.position + PLAYER_Z)
                   // SEGMENT_LENGTH)

    def _turns_passed(self, segment):
        """Curve sections passed from the start line to this unwrapped segment: a turn counts
        once the segment is past the section's last segment."""
        n = self.track.n_segments
        return (segment // n) * len(self._section_ends) + bisect.bisect_right(
            self._section_ends, segment % n)

    def _info(self, telemetry):
        p = self.player
        segment = self._player_segment()
        turns = self._turns_passed(segment) - self._turns_before_start
        self._turns = max(self._turns, turns)  # a collision can put the car back a little
        info = dict(telemetry)
        info.update(lap=p.lap, lap_time=p.lap_time, segment=segment % self.track.n_segments,
                    turns_completed=self._turns, distance=p.distance)
        return info

    def _make_renderer(self, width, height, human):
        return Renderer(self.track, width, height, human=human)

    def _observation(self):
        if self._obs_renderer is None:
            self._obs_renderer = self._make_renderer(self.obs_width, self.obs_height, human=False)
        u = self.np_random.random(2)
        sign = -1.0 if u[1] < 0.5 else 1.0  # randomChoice([-1, 1])
        self.player.bounce = 1.5 * u[0] * self.player.speed / MAX_SPEED * sign
        frame = self._obs_renderer.render(self.player, self.traffic)  # a new array each time
        if self.obs_mode == "gray":
            return to_gray(frame)
        return frame
