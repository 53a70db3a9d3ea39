"""RacerEnv through Gymnasium: API conformance, determinism, stepping, rewards, validation."""
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim
from sim.env import ACTION_SETS, lap_lengths_clock
from sim.render import to_gray
from sim.track import PLAYER_Z
from sim.rewards import REWARD_ALIASES, REWARDS, in_lane, lane, speed_fraction

INFO_KEYS = {"speed", "max_speed", "x", "collision", "off_road", "in_lane", "lane", "progress",
             "lap", "lap_time", "last_lap_time", "segment", "turns_completed", "distance"}
LEFT, RIGHT, FASTER = 0, 1, 2


@pytest.mark.parametrize("env_id", ["Racer-v0", "RacerTraffic-v0"])
def test_check_env(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make(env_id).unwrapped)


def rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return out


def test_determinism_with_traffic_and_sprites():
    actions = np.random.default_rng(1).integers(0, 3, 40)
    a = rollout(gym.make("RacerTraffic-v0"), 7, actions)
    b = rollout(gym.make("RacerTraffic-v0"), 7, actions)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]
    c = rollout(gym.make("RacerTraffic-v0"), 8, actions)
    assert not np.array_equal(a[0][0], c[0][0])  # other sprites


def test_reset_info_and_spaces():
    env = gym.make("Racer-v0")
    obs, info = env.reset(seed=0)
    assert set(info) == INFO_KEYS
    assert obs.shape == (84, 84, 3) and obs.dtype == np.uint8
    # 5 start frames of throttle: 15 updates of 40 -> speed 600
    assert info["speed"] == pytest.approx(600) and info["x"] == 0 and info["lane"] == 1
    assert env.unwrapped.action_names == ("left+faster", "right+faster", "faster")
    assert env.unwrapped.action_keys[0] == (True, False, True, False)
    _, _, _, _, info = env.step(FASTER)
    assert set(info) == INFO_KEYS and info["speed"] == pytest.approx(600 + 12 * 40)


def test_nine_action_set_is_spec_b10_order():
    names = gym.make("Racer-v0", action_set="9").unwrapped.action_names
    assert names == ("left+faster", "left+slower", "left", "right+faster", "right+slower",
                     "right", "faster", "slower", "noop")
    assert len(ACTION_SETS["6"]) == 6 and len(ACTION_SETS["5"]) == 5


def test_observation_is_not_mutated_later():
    env = gym.make("Racer-v0")
    obs, _ = env.reset(seed=0)
    kept = obs.copy()
    for _ in range(5):
        env.step(FASTER)
    np.testing.assert_array_equal(obs, kept)


def test_gray_observation():
    gray = gym.make("Racer-v0", obs_mode="gray", obs_width=64, obs_height=48)
    rgb = gym.make("Racer-v0", obs_width=64, obs_height=48)
    g, _ = gray.reset(seed=3)
    c, _ = rgb.reset(seed=3)
    assert g.shape == (48, 64, 1) and gray.observation_space.shape == (48, 64, 1)
    np.testing.assert_array_equal(g, to_gray(c))


class Recorder:
    """A reward_fn that returns the frame's x and remembers every telemetry it saw."""

    def __init__(self):
        self.seen = []

    def __call__(self, telemetry):
        self.seen.append(dict(telemetry))
        return telemetry["x"] + 1.0


def test_reward_is_the_mean_of_the_frames_and_terminal_frame_alone():
    recorder = Recorder()
    env = gym.make("Racer-v0", reward_fn=recorder)
    env.reset(seed=0)
    recorder.seen.clear()
    _, reward, terminated, _, _ = env.step(LEFT)
    assert not terminated and len(recorder.seen) == 4
    assert reward == pytest.approx(np.mean([t["x"] + 1 for t in recorder.seen]))
    while not terminated:
        recorder.seen.clear()
        _, reward, terminated, _, info = env.step(LEFT)
    last = recorder.seen[-1]
    assert last["off_road"] and info["off_road"] and info["x"] < -0.8 and info["lane"] == -1
    assert reward == last["x"] + 1.0  # only the terminal frame counts
    summed = gym.make("Racer-v0", reward_fn=Recorder(), reward_reduce="sum")
    summed.reset(seed=0)
    _, reward, _, _, _ = summed.step(LEFT)
    assert reward == pytest.approx(sum(t["x"] + 1 for t in summed.unwrapped.reward_fn.seen[-4:]))


def test_r2_terminal_reward_off_road():
    env = gym.make("Racer-v0")
    env.reset(seed=0)
    terminated = False
    while not terminated:
        _, reward, terminated, _, _ = env.step(LEFT)
    assert reward == -0.8


def telemetry(speed=6000.0, x=0.0, collision="", off_road=False, progress=0.5):
    return {"speed": speed, "max_speed": 12000.0, "x": x, "collision": collision,
            "off_road": off_road, "in_lane": in_lane(x), "progress": progress}


def test_reward_known_answers():
    r1, r2 = REWARDS["R1"], REWARDS["R2"]
    assert speed_fraction(6000, 12000) == 0.5
    assert r1(telemetry()) == pytest.approx(0.2 + 5 * 0.5)
    assert r1(telemetry(collision="car")) == -5 and r1(telemetry(off_road=True)) == -5
    assert r1(telemetry(speed=0.0)) == -10
    assert r1(telemetry(speed=12000.0)) == pytest.approx(5.2)
    assert r2(telemetry()) == 0.5                          # in lane: S
    assert r2(telemetry(x=0.4)) == pytest.approx(0.4)      # out of lane: 0.8 S
    assert r2(telemetry(collision="sprite", off_road=True)) == -1  # collision first
    assert r2(telemetry(off_road=True, speed=0.0)) == -0.8          # then off road
    assert r2(telemetry(speed=0.0)) == -1
    saturating = REWARDS["saturating-speed"]
    assert saturating(telemetry(speed=600.0)) == pytest.approx(0.7)  # 0.2 + 10 * 0.05
    assert saturating(telemetry(speed=1200.0)) == 1.0                 # capped from S = 0.08 on
    assert saturating(telemetry(speed=0.0)) == -0.1 and saturating(telemetry(x=0.9,
                                                                            off_road=True)) == -0.5


def test_old_reward_names_are_aliases():
    assert REWARD_ALIASES == {"rishi": "R1", "raphie": "R2", "rishi-1": "saturating-speed"}
    for alias, name in REWARD_ALIASES.items():
        assert REWARDS[alias] is REWARDS[name]
    assert REWARDS["position"](telemetry(progress=0.2)) == pytest.approx(0.6)


def test_in_lane_and_lane():
    assert [in_lane(x) for x in (0.0, 0.2, 0.21, 0.49, 0.5, -0.65, 0.8, 0.81)] == \
        [True, True, False, False, True, True, True, False]
    assert [lane(x, False) for x in (-0.5, 0.0, 0.5)] == [0, 1, 2] and lane(0.9, True) == -1


def test_named_reward_r1_through_the_env():
    env = gym.make("Racer-v0", reward="R1", track="straight")
    env.reset(seed=0)
    _, reward, _, _, info = env.step(FASTER)
    speeds = [600 + 3 * 40 * k for k in range(1, 5)]
    assert reward == pytest.approx(np.mean([0.2 + 5 * s / 12000 for s in speeds]))


def test_random_start_steps():
    env = gym.make("Racer-v0")
    _, plain = env.reset(seed=2)
    _, started = env.reset(seed=2, options={"random_start_steps": 6})
    _, again = env.reset(seed=2, options={"random_start_steps": 6})
    assert started["distance"] > plain["distance"]
    assert started == again
    ctor = gym.make("Racer-v0", random_start_steps=6)
    _, from_ctor = ctor.reset(seed=2)
    assert from_ctor == started


def test_start_position():
    """A fraction of the lap puts the camera there; "random" draws a segment from np_random, so the
    same seed gives the same start; turns are counted from the start, not from the line."""
    env = gym.make("Racer-v0", track="easy", max_laps=1)
    track = env.unwrapped.track
    _, line = env.reset(seed=3)
    _, half = env.reset(seed=3, options={"start_position": 0.5})
    assert env.unwrapped.player.position == pytest.approx(0.5 * track.length + line["distance"])
    assert half["turns_completed"] == 0
    # on the easy track the second (last) curve section ends after mid-lap: one turn to go
    assert track.sections[0][0] + track.sections[0][1] < track.n_segments / 2
    assert track.sections[1][0] + track.sections[1][1] > track.n_segments / 2
    truncated = terminated = False
    info = half
    while not (terminated or truncated):  # the centring driver, across the line
        previous = info
        action = LEFT if info["x"] > 0.1 else RIGHT if info["x"] < -0.1 else FASTER
        _, _, terminated, truncated, info = env.step(action)
        if info["progress"] < previous["progress"]:  # crossed the start line
            assert info["lap"] == 0 and info["turns_completed"] == 1, (
                "off the line, crossing it completes no lap")
    # max_laps=1 from mid-lap: one whole lap length, every section of the lap passed once
    assert truncated and not terminated
    assert info["lap"] == 1 and info["turns_completed"] == 2
    assert track.length <= info["distance"] < track.length + 12 * 200, (
        "truncated on the step that completed the lap length (a step moves at most 12 segments)")
    starts = set()
    for seed in range(5):
        _, first = env.reset(seed=seed, options={"start_position": "random"})
        _, again = env.reset(seed=seed, options={"start_position": "random"})
        assert first == again and first["turns_completed"] == 0
        starts.add(first["segment"])
    assert len(starts) == 5  # 5 draws out of 375 segments
    ctor = gym.make("Racer-v0", track="easy", start_position="random")
    assert ctor.reset(seed=4)[1] == env.reset(seed=4, options={"start_position": "random"})[1]


def test_start_x_and_start_speed():
    """start_x and start_speed set the player before the 5 throttle frames (straight road: no
    drift; 15 updates of ACCEL * dt = 40 each, clamped at max speed)."""
    env = gym.make("Racer-v0", track="straight")
    _, info = env.reset(seed=0, options={"start_x": -0.6, "start_speed": 0.5})
    assert info["x"] == -0.6 and info["lane"] == 0
    assert info["speed"] == pytest.approx(0.5 * 12000 + 15 * 40)
    # 15 updates from 6000 units/s, speeding up 40 per update: sum of (6000 + 40 k) / 60, k < 15
    assert info["distance"] == pytest.approx(sum(6000 + 40 * k for k in range(15)) / 60)
    _, info = env.reset(seed=0, options={"start_speed": 1.0})
    assert info["speed"] == 12000 and info["x"] == 0
    ctor = gym.make("Racer-v0", track="straight", start_x=-0.6, start_speed=0.5)
    assert ctor.reset(seed=0)[1] == env.reset(
        seed=0, options={"start_x": -0.6, "start_speed": 0.5})[1]


def test_lap_lengths_clock_counts_whole_lap_lengths():
    dt = 1 / 60
    assert lap_lengths_clock(0, 2.0, 0.0, 999.0, 1000) == (0, 2.0 + dt, 0.0)
    assert lap_lengths_clock(0, 2.0, 0.0, 1000.0, 1000) == (1, 0.0, 2.0), (
        "the update reaching the lap length completes the lap and restarts the clock")
    assert lap_lengths_clock(1, 0.5, 2.0, 1500.0, 1000) == (1, 0.5 + dt, 2.0)
    assert lap_lengths_clock(1, 3.0, 2.0, 2000.0, 1000) == (2, 0.0, 3.0)


def test_max_laps_off_the_line_is_whole_lap_lengths():
    """At top speed on the straight track every update moves exactly one segment, so a lap length
    from mid-lap takes n_segments updates and its lap time is the n_segments - 1 updates before
    the completing one."""
    env = gym.make("Racer-v0", track="straight", max_laps=2)
    n = env.unwrapped.track.n_segments
    _, info = env.reset(seed=0, options={"start_position": 0.25, "start_speed": 1.0})
    laps = []
    truncated = False
    while not truncated:
        lap = info["lap"]
        _, _, terminated, truncated, info = env.step(FASTER)
        assert not terminated
        assert info["lap"] == info["distance"] // env.unwrapped.track.length
        if info["lap"] > lap:
            laps.append(info["last_lap_time"])
    # the reset plays 15 updates, each step 12: the first step end at or after update 2n
    updates = 15 + 12 * -(-(2 * n - 15) // 12)
    assert info["lap"] == 2 and info["distance"] == 200 * updates, (
        "truncated at the end of the step in which the second lap length was completed")
    assert laps == [pytest.approx((n - 1) / 60), pytest.approx((n - 1) / 60)]


def test_diverse_starts_are_deterministic():
    """Same seed, same options and same actions: identical frames and infos, with traffic."""
    options = {"start_position": "random", "start_x": 0.4, "start_speed": 0.3,
               "random_start_steps": 3}
    actions = np.random.default_rng(5).integers(0, 9, 30)

    def frames(env, seed, options):
        obs, info = env.reset(seed=seed, options=options)
        out = [(obs, info)]
        for action in actions:
            obs, reward, terminated, truncated, info = env.step(int(action))
            out.append((obs, reward, terminated, truncated, info))
            if terminated or truncated:
                break
        return out

    env = gym.make("RacerTraffic-v0", action_set="9")
    a, b = frames(env, 11, options), frames(gym.make("RacerTraffic-v0", action_set="9"), 11,
                                            options)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]
    moved = frames(env, 11, {**options, "start_x": -0.4})
    assert moved[0][1]["x"] != a[0][1]["x"] and not np.array_equal(moved[0][0], a[0][0])


@pytest.mark.parametrize("option, value", [
    ("start_x", 0.8), ("start_x", -1.0), ("start_x", "left"), ("start_x", True),
    ("start_speed", -0.1), ("start_speed", 1.5), ("start_speed", None),
    ("start_speeds", 0.5)])
def test_bad_start_x_and_speed_raise_value_error(option, value):
    env = sim.RacerEnv()
    with pytest.raises(ValueError, match=option):
        env.reset(seed=0, options={option: value})
    if option != "start_speeds":
        with pytest.raises(ValueError, match=option):
            sim.RacerEnv(**{option: value})


@pytest.mark.parametrize("value", [1.0, -0.1, "middle", True, None])
def test_bad_start_position_raises_value_error(value):
    with pytest.raises(ValueError, match="start_position"):
        sim.RacerEnv(start_position=value)
    env = sim.RacerEnv()
    with pytest.raises(ValueError, match="start_position"):
        env.reset(seed=0, options={"start_position": value})


def test_truncation_on_max_steps_and_max_laps():
    env = gym.make("Racer-v0", track="straight", max_steps=3)
    env.reset(seed=0)
    assert [env.step(FASTER)[3] for _ in range(3)] == [False, False, True]
    env = gym.make("Racer-v0", track="straight", max_laps=1)
    env.reset(seed=0)
    for steps in range(1, 200):
        _, _, terminated, truncated, info = env.step(FASTER)
        if truncated:
            break
    assert truncated and not terminated and info["lap"] == 1
    assert 40 < steps < 100  # 100,000 units: 5 s to top speed, then 60 segments/s


def steps_to_the_end(env, limit):
    """Drive straight ahead on the straight track (never off the road) for at most `limit`
    steps: (steps taken, terminated, truncated)."""
    env.reset(seed=0)
    for steps in range(1, limit + 1):
        _, _, terminated, truncated, _ = env.step(FASTER)
        if terminated or truncated:
            return steps, terminated, truncated
    return limit, False, False


@pytest.mark.parametrize("env_id", ["Racer-v0", "RacerTraffic-v0"])
def test_the_registered_ids_carry_the_trainers_time_limit(env_id, dqn):
    assert gym.spec(env_id).max_episode_steps == sim.MAX_EPISODE_STEPS == 5_000
    assert dqn.Args().max_episode_steps == sim.MAX_EPISODE_STEPS, "the trainer's default"
    assert gym.make(env_id).spec.max_episode_steps == 5_000


def test_a_driver_that_never_crashes_ends_its_episode_at_the_time_limit():
    """Without the limit this car drives on forever (and evaluate_policy with it)."""
    env = gym.make("Racer-v0", track="straight", obs_width=36, obs_height=36)
    assert steps_to_the_end(env, 6_000) == (5_000, False, True)
    env = gym.make("Racer-v0", track="straight", obs_width=36, obs_height=36,
                   max_episode_steps=7)
    assert steps_to_the_end(env, 6_000) == (7, False, True)


def test_the_trainers_env_ends_by_max_episode_steps_alone(dqn, monkeypatch):
    """The trainer truncates by --max-episode-steps (0: never, the paper), in training and in
    evaluation, whatever limit the id carries: here a registered limit of 3 steps."""
    monkeypatch.setattr(gym.spec("Racer-v0"), "max_episode_steps", 3)
    assert steps_to_the_end(gym.make("Racer-v0", track="straight"), 100) == (3, False, True)
    args = dqn.Args(track="straight", obs_size=36, max_episode_steps=0)
    assert steps_to_the_end(dqn.make_env(args), 100) == (100, False, False)
    assert steps_to_the_end(dqn.make_env(args, max_laps=9), 100) == (100, False, False)
    args = dqn.Args(track="straight", obs_size=36, max_episode_steps=10)
    assert steps_to_the_end(dqn.make_env(args), 100) == (10, False, True)
    assert steps_to_the_end(dqn.make_env(args, max_laps=9), 100) == (10, False, True)


def test_turns_completed_on_the_easy_track():
    env = gym.make("Racer-v0", track="easy", max_laps=1)
    _, info = env.reset(seed=0)
    truncated = terminated = False
    while not (terminated or truncated):  # a simple centring driver
        action = LEFT if info["x"] > 0.1 else RIGHT if info["x"] < -0.1 else FASTER
        _, _, terminated, truncated, info = env.step(action)
    assert truncated and info["turns_completed"] == len(env.unwrapped.track.sections) == 2


def test_the_env_runs_without_pygame(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)  # `import pygame` now fails
    env = gym.make("Racer-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(FASTER)
    assert env.render().shape == (360, 480, 3)
    with pytest.raises(gym.error.DependencyNotInstalled, match=r"dqn-racer\[play\]"):
        env.unwrapped.get_keys_to_action()


def test_render_human_view():
    env = gym.make("Racer-v0", render_mode="rgb_array", render_width=160, render_height=120)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8


@pytest.mark.parametrize("kwargs, value", [
    ({"track": "v9"}, "'v9'"), ({"obs_mode": "hsv"}, "'hsv'"), ({"action_set": "7"}, "'7'"),
    ({"reward": "R3"}, "'R3'"), ({"obs_width": 0}, "obs_width"), ({"obs_height": -4}, "-4"),
    ({"render_width": 0}, "render_width"), ({"x_bound": 0}, "x_bound"),
    ({"x_bound": -1.0}, "-1.0"), ({"reward_reduce": "max"}, "'max'"),
    ({"max_steps": 0}, "max_steps"), ({"traffic": -1}, "traffic"),
    ({"render_mode": "window"}, "'window'"), ({"reward_fn": 3}, "reward_fn"),
    ({"track": "random", "track_seed": "a"}, "track_seed"), ({"track_seed": -1}, "-1"),
])
def test_bad_arguments_raise_value_error_naming_the_value(kwargs, value):
    with pytest.raises(ValueError, match=value):
        sim.RacerEnv(**kwargs)


@pytest.mark.parametrize("action", [3, -1, 1.5, "0"])
def test_bad_action_raises_value_error(action):
    env = sim.RacerEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


def test_a_fast_start_has_no_car_within_braking_distance():
    """At start_speed 1 the reset clears start_clearance(1.0, 27) = 38 segments ahead; in the 5
    throttle frames (15 updates) the player gains at most 15 * 0.75 segments on a car, so at
    the first observation every car ahead is more than 38 - 11.25 - 1 segments away (and no car
    behind can pass a player at top speed). Below the slowest car's speed nothing is moved."""
    env = gym.make("RacerTraffic-v0")
    sim_env = env.unwrapped
    n = sim_env.track.n_segments
    nearest = []
    for seed in range(5):
        env.reset(seed=seed, options={"start_position": 0.5, "start_speed": 1.0})
        player = (sim_env.player.position + PLAYER_Z) // 200
        gaps = (sim_env.traffic.z // 200 - player) % n
        nearest.append(gaps[gaps < n / 2].min())
    assert min(nearest) > 25, nearest
    env.reset(seed=3, options={"start_position": 0.5})
    still = sim_env.traffic.z.copy()
    env.reset(seed=3, options={"start_position": 0.5, "start_speed": 0.2})
    np.testing.assert_array_equal(sim_env.traffic.z, still)
