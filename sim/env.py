"""RacerEnv: JavaScript Racer as a Gymnasium environment, stepped like the cs231n-project browser.

Deviations from JavaScript Racer / the cs231n-project environment:
- No browser: the frame is rendered straight at the observation size (never 480x360 shrunk),
  so it is not the browser's bilinear downscale, and there is no blank first frame and no
  one-step frame lag (the likely capture bug of original_game.md B2).
- The terminal test also fires on roadside-sprite collisions (the fork's flag only covered cars;
  with the default x_bound 0.8 a sprite can only be hit beyond |x| > 1, after going off road).
- Episodes can be truncated (max_steps, max_laps); the original ran until a crash.
- Reset rebuilds sprites and cars from the env's np_random instead of reloading the page; the
  road geometry is built once per env. Like the page's first post, reset plays 5 frames with
  the throttle held before the first observation; the agent's first action then covers the
  usual 4 frames (the page's first post covered those 5 frames with no choice of action).
- "random" tracks with track_seed=None use seed 0, so every env gets the same layout.
- A start faster than the slowest car (start_speed > 0.25; the game starts at 0) has no car
  within braking distance ahead (physics.start_clearance; see tutorial.md section 13 for the
  measurement behind it).
"""
import bisect

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim import physics
from sim.physics import PlayerState, clear_ahead, make_traffic, start_clearance
from sim.render import Renderer, to_gray
from sim.rewards import REWARDS, in_lane, lane
from sim.track import (MAX_SPEED, PLAYER_Z, SEGMENT_LENGTH, STEP, TRACK_NAMES, make_track,
                       random_track, with_sprites)
from sim.window import Window, import_pygame, lap_caption

SUB_FRAMES = 4           # rendered frames per agent step (the page's action repeat)
PHYSICS_PER_FRAME = 3    # 0.05 s per frame at 60 Hz
SECONDS_PER_STEP = SUB_FRAMES * PHYSICS_PER_FRAME * STEP  # 0.2 s of game time
START_FRAMES = 5         # the first post of an episode covered 5 frames (original_game.md B2)
START_KEYS = (False, False, True, False)  # keyFaster starts true
OBS_MODES = ("rgb", "gray")
KEY_NAMES = ("left", "right", "faster", "slower")


def _action_table(keep):
    """Key combinations in the order of original_game.md B10: nest left, right, faster, slower,
    True first."""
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
    "5": _action_table(lambda left, right, faster, slower: not slower
                       and (faster or left or right)),
    "6": _action_table(lambda left, right, faster, slower: not slower),
    "9": _action_table(lambda left, right, faster, slower: True),
}
PLAY_ACTION_SET = "9"  # the only set with every arrow-key combination, the brake and "noop"


def action_name(keys):
    words = [name for name, held in zip(KEY_NAMES, keys) if held]
    return "+".join(words) or "noop"


def _check_int(name, value, minimum, allow_none=False):
    """A ValueError naming `name` unless `value` is an integer >= minimum (or None if allowed)."""
    if value is None and allow_none:
        return
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}"
                         f"{' or None' if allow_none else ''}, got {value!r}")


def _check_start_x(value, x_bound):
    if (not isinstance(value, (int, float, np.floating)) or isinstance(value, bool)
            or not abs(value) < x_bound):
        raise ValueError(f"start_x must be a number with |start_x| < x_bound ({x_bound}), "
                         f"got {value!r}")


def _check_start_speed(value):
    if (not isinstance(value, (int, float, np.floating)) or isinstance(value, bool)
            or not 0 <= value <= 1):
        raise ValueError(f"start_speed must be a fraction of max speed in [0, 1], got {value!r}")


def _check_start_position(value):
    if isinstance(value, str) and value == "random":
        return
    if (not isinstance(value, (int, float, np.floating)) or isinstance(value, bool)
            or not 0 <= value < 1):
        raise ValueError(f"start_position must be 'random' or a fraction of the lap in [0, 1), "
                         f"got {value!r}")


RESET_OPTIONS = ("random_start_steps", "start_position", "start_x", "start_speed")


def lap_lengths_clock(lap, lap_time, last_lap_time, distance, lap_length, dt=STEP):
    """The lap counter and clock after one physics update of dt for a start off the start line:
    a lap is completed each time `distance` (driven since the reset) reaches another whole
    lap length; like the game's clock, the completing update starts the next lap at 0.
    Returns (lap, lap_time, last_lap_time)."""
    if distance >= (lap + 1) * lap_length:
        return lap + 1, 0.0, lap_time
    return lap, lap_time + dt, last_lap_time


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
    `get_keys_to_action()` maps arrow keys to these actions (left/right steer, up is faster,
    down is slower); playing by keyboard needs action_set "9", the only set where every
    combination of arrows, and no key at all, is an action.

    ## Observation Space
    Box(0, 255, (obs_height, obs_width, 3), uint8) RGB, or (obs_height, obs_width, 1) luminance
    with obs_mode="gray": the game's view without HUD after the last frame of the step,
    rendered straight at that size.

    ## Rewards
    The mean (reward_reduce="mean", the paper) or sum over the step's frames of a per-frame
    reward from sim.rewards.REWARDS: "R2" (default; paper eq. 9: -1 collision, -0.8 off road,
    -1 stopped, else S in lane, 0.8 S out of lane), "R1" (eq. 8), "saturating-speed",
    "position" (the old names "raphie", "rishi", "rishi-1" are aliases), or any
    reward_fn(telemetry) -> float. On a terminal step the reward is the terminal frame's alone.

    ## Starting State
    Position 0 (the start line), speed 0, x 0, with the throttle held for 5 frames (the page's
    first post), then random_start_steps uniformly random actions from np_random.
    start_position="random" instead starts at the beginning of a segment drawn uniformly from
    np_random (for training on every part of the lap, "exploring starts"), and a number in
    [0, 1) starts at that fraction of the lap; start_x sets the lateral position and
    start_speed the speed (a fraction of max speed) before the 5 frames. If the 5 frames or
    the random actions end the episode (a crash, |x| > x_bound), reset starts again with fresh
    draws (up to 100 times, then RuntimeError). With sprites and traffic, roadside sprites and
    cars are re-drawn from np_random at every reset; at a start_speed above the slowest car's
    (0.25), the cars drawn within physics.start_clearance segments ahead of the player (2 at
    0.3, 9 at 0.5, 38 at 1.0: braking alone then avoids every car) are moved to segments drawn
    uniformly from the rest of the lap.

    ## Episode End
    Terminated after the frame on which the car hits a car or a roadside sprite or |x| > x_bound
    (the remaining frames of the step are not played). Truncated after max_steps agent steps or
    max_laps completed laps (info["lap"] >= max_laps; both off by default; off the start
    line that is after max_laps lap lengths driven, see Information). Standing still is
    penalised, not terminal.

    ## Information
    `info` (from reset and every step) holds the state after the step's last played frame. Every
    key has one type in every step (vector envs stack them):
    - speed (float, world units/s): 0 to max_speed; a segment is 200 units long.
    - max_speed (float, world units/s): 12000, one segment per physics update; S = speed /
      max_speed is the paper's eq. 7.
    - x (float, road half-widths): lateral position, 0 the centre line, +-1 the road edges,
      clamped to +-3.
    - collision (str): "car" or "sprite" when the last frame hit one (the step is then
      terminal), "" otherwise.
    - off_road (bool): |x| > x_bound (terminal).
    - in_lane (bool): inside R2's lane bands, |x| <= 0.2 or 0.5 <= |x| <= 0.8.
    - lane (int): 0 left, 1 centre, 2 right, -1 when off_road.
    - progress (float, fraction of the lap): the camera's position along the lap, in [0, 1).
    - segment (int): the player's segment, 0 to n_segments - 1.
    - lap (int): laps completed. From the start line (start position 0, also when "random"
      draws segment 0): the game's rule, start-line crossings with the lap clock running (the
      first crossing only starts the clock). From anywhere else: whole lap lengths driven
      since the reset, int(distance // track.length); crossing the start line counts nothing.
    - lap_time (float, s of game time): time on the current lap, as the HUD shows it (the game
      starts the clock once the car is past the start line; off the line the clock runs from
      the reset and restarts at each whole lap length).
    - last_lap_time (float, s of game time): the last completed lap, 0.0 before the first.
      From the start line only with random_start_steps 0 is the first lap a whole timed lap
      (the reset's 5 frames and random actions are on its clock); off the line it includes
      them too.
    - turns_completed (int): curve sections passed since the reset (a section counts when the
      player passes its last segment, so a start inside a curve counts that curve on leaving
      it; a full lap length from anywhere passes every section of the lap once).
    - distance (float, world units): driven since the reset (the reset's 5 frames and random
      actions included); distance / env.unwrapped.track.length is the number of laps driven.

    ## Arguments
    - track: "v2" (default, curves only), "v4" (hills and bumps), "straight", "easy" or
      "random" (a seeded layout of the game's sections).
    - track_seed: the layout of "random" (an integer >= 0; None means 0).
    - traffic: number of cars (0 on Racer-v0, 200 on RacerTraffic-v0).
    - sprites: v4's roadside sprites, re-drawn at every reset (True on RacerTraffic-v0).
    - obs_mode: "rgb" (default) or "gray"; obs_width, obs_height: the observation size (84).
    - action_set: "3" (default), "5", "6" or "9" (see Action Space).
    - reward: a name in sim.rewards.REWARDS ("R2"); reward_fn: a callable replacing it;
      reward_reduce: "mean" (default) or "sum" over the step's frames.
    - x_bound: the terminal |x| (0.8; the road edge is 1).
    - max_steps, max_laps: truncation limits (None: off).
    - random_start_steps: random actions played by reset (0); start_position: 0.0 (the start
      line), a fraction of the lap in [0, 1), or "random"; start_x: the lateral position at the
      start, |start_x| < x_bound (0.0); start_speed: the speed at the start, a fraction of max
      speed in [0, 1] (0.0). See Reset Options.
    - render_mode: None, "rgb_array" (render() returns the render_height x render_width human
      view with the HUD) or "human" (the same view in a pygame window, drawn by every reset and
      step at metadata["render_fps"] steps per second; needs the `play` extra).
    - render_width, render_height: the human view's size (480 x 360, the browser's canvas).

    Example:
        gymnasium.make("Racer-v0", track="v4", obs_mode="gray", max_laps=1)

    metadata["render_fps"] is 5 agent steps per second: with 0.2 s of game time per step, the
    game runs at its own speed (the browser's 60 frames per second).

    ## Reset Options
    `reset(seed=..., options={...})` overrides the constructor's values of these keys for that
    episode only (any other key is a ValueError):
    - start_position: 0.0 (the start line), a fraction of the lap in [0, 1) (the camera's
      position, start_position * track.length), or "random" (a segment drawn from np_random).
    - start_x (float): the player's x at the start, |start_x| < x_bound.
    - start_speed (float): the speed at the start as a fraction of max speed, in [0, 1].
    - random_start_steps (int >= 0): uniformly random actions from np_random after the start.
    The reset then holds the throttle for 5 frames and plays the random actions (see Starting
    State). Off the start line, info["lap"] counts whole lap lengths driven and max_laps ends
    the episode once distance >= max_laps * track.length; turns_completed and distance count
    from the reset (see Information). The same seed, options and actions give the same frames.
    Example, a diverse evaluation start:
    `env.reset(seed=200, options={"start_position": "random", "start_x": -0.3,
    "start_speed": 0.5, "random_start_steps": 10})`.

    ## Version History
    - v0: the ids registered in sim/__init__.py. info["lane"] is -1 off the road and
      info["collision"] is "" without a collision (both were None in earlier commits, which
      vector envs could not stack); info["last_lap_time"] is new. The reset options start_x and
      start_speed are new, and off the start line info["lap"] counts whole lap lengths.
    """

    metadata = {"render_modes": ["human", "rgb_array"],
                "render_fps": round(1 / SECONDS_PER_STEP)}

    def __init__(self, track="v2", track_seed=None, traffic=0, sprites=False,
                 obs_mode="rgb", obs_width=84, obs_height=84,
                 action_set="3", reward="R2", reward_fn=None, reward_reduce="mean",
                 x_bound=0.8, max_steps=None, max_laps=None, random_start_steps=0,
                 start_position=0.0, start_x=0.0, start_speed=0.0, render_mode=None,
                 render_width=480, render_height=360):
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
            raise ValueError(f"unknown render_mode {render_mode!r}; expected None or one of "
                             f"{self.metadata['render_modes']}")
        if not isinstance(x_bound, (int, float)) or isinstance(x_bound, bool) or not x_bound > 0:
            raise ValueError(f"x_bound must be a positive number, got {x_bound!r}")
        for name, value in (("obs_width", obs_width), ("obs_height", obs_height),
                            ("render_width", render_width), ("render_height", render_height)):
            _check_int(name, value, minimum=1)
        _check_int("traffic", traffic, minimum=0)
        _check_int("track_seed", track_seed, minimum=0, allow_none=True)
        _check_int("max_steps", max_steps, minimum=1, allow_none=True)
        _check_int("max_laps", max_laps, minimum=1, allow_none=True)
        _check_int("random_start_steps", random_start_steps, minimum=0)
        _check_start_position(start_position)
        _check_start_x(start_x, x_bound)
        _check_start_speed(start_speed)

        # the road without sprites, built once; self.track is the road being driven (a copy of
        # it with this episode's sprites when sprites=True)
        self._layout = (random_track(0 if track_seed is None else track_seed)
                        if track == "random" else make_track(track))
        self.track = self._layout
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
        self.start_x = start_x
        self.start_speed = start_speed
        self.render_mode = render_mode

        self.action_space = spaces.Discrete(len(self.action_keys))
        channels = 3 if obs_mode == "rgb" else 1
        self.observation_space = spaces.Box(0, 255, (self.obs_height, self.obs_width, channels),
                                            np.uint8)
        self._section_ends = [first + count for first, count, _ in self.track.sections]
        self._obs_renderer = self._human_renderer = None
        self._window = None
        self.player = PlayerState()
        self.traffic = None

    # --- Gymnasium API ---
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - set(RESET_OPTIONS)
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; expected some of "
                             f"{RESET_OPTIONS}")
        start = {name: options.get(name, getattr(self, name)) for name in RESET_OPTIONS}
        _check_int("random_start_steps", start["random_start_steps"], minimum=0)
        _check_start_position(start["start_position"])
        _check_start_x(start["start_x"], self.x_bound)
        _check_start_speed(start["start_speed"])
        if self.sprites:
            self.track = with_sprites(self._layout, self.np_random)
            for renderer in (self._obs_renderer, self._human_renderer):
                if renderer is not None:  # same road: keep its prepared arrays
                    renderer.set_sprites(self.track)
        for _ in range(100):
            if self._start_episode(**start):
                break
        else:
            raise RuntimeError(f"the start ({START_FRAMES} throttle frames, then "
                               f"random_start_steps={start['random_start_steps']}) ended the "
                               f"episode in 100 fresh starts in a row: {start}")
        obs, info = self._observation(), self._info(self._telemetry)
        if self.render_mode == "human":
            self._show(info)
        return obs, info

    def step(self, action):
        if not (type(action) is int and 0 <= action < self.action_space.n  # the usual case
                or self.action_space.contains(action)):
            raise ValueError(f"action {action!r} is not in the action space {self.action_space}")
        obs, reward, terminated, info = self._play(self.action_keys[int(action)])
        self.steps += 1
        truncated = not terminated and (
            (self.max_steps is not None and self.steps >= self.max_steps)
            or (self.max_laps is not None and self.player.lap >= self.max_laps))
        if self.render_mode == "human":
            self._show(info)
        return obs, reward, terminated, truncated, info

    def render(self):
        """The human view (render_mode "rgb_array"); None otherwise ("human" draws its window
        at every reset and step)."""
        if self.render_mode != "rgb_array":
            return None
        return self._human_view()

    def close(self):
        if self._window is not None:
            self._window.close()
            self._window = None

    def get_keys_to_action(self):
        """Arrow keys (pygame key codes) -> action, for gymnasium.utils.play: left/right steer,
        up is faster, down is slower. Every key combination of the action set is mapped; with
        action_set "9" no key at all is action 8 ("noop"), play's `noop` argument."""
        pygame = import_pygame()
        codes = (pygame.K_LEFT, pygame.K_RIGHT, pygame.K_UP, pygame.K_DOWN)  # KEY_NAMES' order
        table = {}
        for action, keys in enumerate(self.action_keys):
            held = tuple(sorted(code for code, down in zip(codes, keys) if down))
            if held:
                table[held] = action
        return table

    # --- internals ---
    def _human_view(self):
        if self._human_renderer is None:
            self._human_renderer = self._make_renderer(self.render_width, self.render_height,
                                                       human=True)
        return self._human_renderer.render(self.player, self.traffic)

    def _show(self, info):
        if self._window is None:
            self._window = Window(self.render_width, self.render_height,
                                  self.metadata["render_fps"])
        self._window.show(self._human_view(), lap_caption(info))

    def _start_episode(self, random_start_steps, start_position, start_x, start_speed):
        """Set up a fresh episode; False if the random start ended it."""
        if start_position == "random":
            start_position = self.np_random.integers(self.track.n_segments) / self.track.n_segments
        self.player = PlayerState(position=start_position * self.track.length, x=float(start_x),
                                  speed=float(start_speed) * MAX_SPEED)
        # off the line the game's start-line lap rule would count a part lap: count lengths
        self._laps_by_length = start_position != 0
        self.traffic = (make_traffic(self.track, self.np_random, self.n_cars)
                        if self.n_cars else None)
        clearance = start_clearance(start_speed, START_FRAMES * PHYSICS_PER_FRAME
                                    + SUB_FRAMES * PHYSICS_PER_FRAME)
        if self.traffic is not None and clearance:
            start_segment = int((self.player.position + PLAYER_Z) // SEGMENT_LENGTH)
            clear_ahead(self.track, self.traffic, start_segment, clearance, self.np_random)
        self.steps = 0
        self._wraps = 0
        self._turns = 0
        self._turns_before_start = self._turns_passed(self._player_segment())
        for _ in range(START_FRAMES):  # at start_speed > 0 these can already end it
            self._telemetry = self._frame_telemetry(self._frame(START_KEYS))
            if self._telemetry["collision"] or self._telemetry["off_road"]:
                return False
        for action in self.np_random.integers(0, self.action_space.n, random_start_steps):
            terminated = self._play(self.action_keys[int(action)], render=False)[2]
            if terminated:
                return False
        return True

    def _frame(self, keys):
        """Three physics updates; the first collision among them ("car", "sprite"), else ""."""
        collision = ""
        step, track, player, traffic = physics.step, self.track, self.player, self.traffic
        half_lap = track.length / 2
        for _ in range(PHYSICS_PER_FRAME):
            previous = player.position
            if self._laps_by_length:
                clock = player.lap, player.lap_time, player.last_lap_time
            hit = step(track, player, traffic, keys)
            if self._laps_by_length:
                player.lap, player.lap_time, player.last_lap_time = lap_lengths_clock(
                    *clock, player.distance, track.length)
            if hit and not collision:
                collision = hit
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
                rewards = [reward]  # the terminal frame's reward alone (original_game.md B9)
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
        info.update(lap=p.lap, lap_time=p.lap_time, last_lap_time=p.last_lap_time,
                    segment=segment % self.track.n_segments, turns_completed=self._turns,
                    distance=p.distance)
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
