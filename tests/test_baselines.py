"""The baselines of the results table, run through the trainer's own evaluation.

The scripted look-ahead driver proves that full laps of the paper's track are physically
reachable with 3 actions and a decision every 0.2 s — if it fails, the simulator or the
evaluation is broken, not the agent."""
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import baselines  # noqa: E402
import dqn_racer  # noqa: E402
import sim  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402
from sim import recording  # noqa: E402
from sim.track import MAX_SPEED, PLAYER_Z, SEGMENT_LENGTH  # noqa: E402


def test_scripted_target_is_the_inside_of_the_coming_bend():
    curve = np.zeros(100)
    curve[10:40] = 4.0   # a right-hand (+4) bend starting 10 segments ahead of segment 0
    # from segment 0 the driver looks at segments 1..20, 11 of them in the bend
    assert baselines.scripted_target_x(curve, 0) == pytest.approx(0.2 * 4.0 * 11 / 20), (
        "the target is 0.2 x the mean curve of the next 20 segments")
    assert baselines.scripted_target_x(curve, 15) == pytest.approx(0.6), "clamped at 0.6"
    assert baselines.scripted_target_x(-curve, 15) == pytest.approx(-0.6), "left bends: x < 0"
    assert baselines.scripted_target_x(curve, 60) == 0.0, "centred on a straight"


def test_scripted_driver_completes_laps_and_random_does_not(capsys):
    common = ["--episodes", "2", "--seed", "3", "--eval-laps", "1"]
    scripted = baselines.main(["--policy", "scripted", *common])["total"]
    assert scripted["laps"] == 2 and scripted["crashes"] == 0, (
        "the look-ahead driver must complete a lap of v2 from both random starts")
    assert scripted["turns_completed"] == 2 * 20, "a lap of v2 has 20 curve sections"
    random = baselines.main(["--policy", "random", *common])["total"]
    assert random["crashes"] == 2 and random["laps"] == 0, "random driving crashes early"


def test_curve_speed_limit_is_where_steering_beats_the_drift():
    # 2 s >= 2 * 0.3 * |c| * s^2  ->  s <= 1 / (0.3 |c|), times the 0.9 margin
    assert baselines.curve_speed_limit([0.0, 2.0, 4.0, -6.0]) == pytest.approx(
        [1.0, 1.0, 0.9 / 1.2, 0.9 / 1.8])


def test_bend_speed_brakes_in_time_for_the_bend_ahead():
    curve = np.zeros(200)
    curve[20:80] = 4.0   # limit 0.75 from segment 20 on
    # at speed 1 one decision covers 12 segments, then 8 segments (8/60 s at s = 1) to brake in
    assert baselines.bend_speed(curve, 0, 1.0) == pytest.approx(np.sqrt(0.75 ** 2 + 2 * 8 / 60))
    assert baselines.bend_speed(curve, 10, 1.0) == pytest.approx(0.75), "no room left: 0.75 now"
    assert baselines.bend_speed(curve, 100, 1.0) == 1.0, "a straight ahead"


def test_throttle_is_the_fastest_choice_within_the_limit():
    assert baselines.throttle_for(0.5, 0.6) == (True, False)
    assert baselines.throttle_for(1.0, 1.0) == (True, False), "at max speed, full throttle"
    assert baselines.throttle_for(0.5, 0.47) == (False, False), "coasting loses 0.04"
    assert baselines.throttle_for(0.5, 0.4) == (False, True), "braking loses 0.2"


def test_speed_profile_and_lateral_rollout_follow_the_physics():
    straight = np.zeros(1000)
    travelled, moving, after, curves, keys = baselines.speed_profile(straight, 0.0, 1.0, 1.0)
    assert keys == (True, False) and np.all(moving == 1.0) and np.all(after == 1.0)
    np.testing.assert_allclose(travelled, 200.0 * np.arange(15 * 12), err_msg="a segment each")
    # braking at cap 0.2 from speed 1: -1/60 per update until 0.2 is in reach of a decision
    _, _, slowed, _, keys = baselines.speed_profile(straight, 0.0, 1.0, 0.2)
    assert keys == (False, True) and slowed[11] == pytest.approx(0.8)
    xs, steer = baselines.lateral_rollout(0.0, np.array([0.6, 0.0]), moving, curves)
    # steering moves x by 2 s dt per update: 0.4 per decision at top speed
    assert steer.tolist() == [1, 0] and xs[0, 11] == pytest.approx(0.4) and np.all(xs[1] == 0)
    bend = np.full(180, 4.0)  # +4 drifts x left by 2 * 0.3 * 4 / 60 = 0.04 per update at s = 1
    xs, _ = baselines.lateral_rollout(0.0, np.array([-1.0]), moving, bend)
    assert xs[0, 11] == pytest.approx(12 * (-2 / 60 - 0.04))


def test_first_crash_meets_a_slower_car_in_the_players_segment():
    travelled, moving = 200.0 * np.arange(180), np.ones(180)
    xs = np.zeros((2, 180))
    xs[1] = 0.6
    car = (np.array([1000.0]), np.zeros((180, 1)), np.array([0.5]), np.array([0.3]))
    # player's segment before update u: u; the car's after it: (1000 + 100 (u + 1)) // 200,
    # equal first at u = 10; at x 0.6 the centres are 0.6 apart, more than 0.24 + 0.05
    assert baselines.first_crash(xs, travelled, moving, 0.0, car, 1.0).tolist() == [10, 180]
    faster_car = (car[0], car[1], np.array([1.0]), car[3])
    assert baselines.first_crash(xs, travelled, moving, 0.0, faster_car, 1.0).tolist() == [
        180, 180], "a car at least as fast is never hit"
    assert baselines.first_crash(xs, travelled, moving, 0.0, car, 0.6).tolist() == [10, 0], (
        "x 0.6 is beyond x_bound 0.6 - 0.05")


def place_cars(env, gaps, offsets, speed):
    """Replace the env's traffic with cars `gaps` segments ahead of the player."""
    sim_env = env.unwrapped
    segment = (sim_env.player.position + PLAYER_Z) // SEGMENT_LENGTH
    traffic = sim_env.traffic
    traffic.z = (segment + np.asarray(gaps, dtype=float)) * SEGMENT_LENGTH
    traffic.offset = np.asarray(offsets, dtype=float)
    traffic.speed = np.full(len(gaps), speed * MAX_SPEED)
    traffic.kind = np.full(len(gaps), traffic.kind[0])
    traffic.plan = None


def drive(env, steps):
    """scripted9 for `steps` steps without a crash: (speed as a fraction of max, segment) after
    each step, as two arrays."""
    speeds, segments = [], []
    for _ in range(steps):
        _, _, terminated, _, info = env.step(baselines.scripted9_action(env))
        assert not terminated, f"scripted9 crashed: {info['collision'] or 'off road'}"
        speeds.append(info["speed"] / MAX_SPEED)
        segments.append(info["segment"])
    return np.array(speeds), np.array(segments)


def gap_to_first_car(env):
    """World units from the player to car 0, in (-lap / 2, lap / 2]."""
    length = env.track.length
    return (env.traffic.z[0] - env.player.position - PLAYER_Z + length / 2) % length - length / 2


def test_scripted9_passes_a_slow_car_in_its_lane():
    env = sim.RacerEnv(track="straight", traffic=1, action_set="9")
    env.reset(seed=0, options={"start_speed": 1.0})
    place_cars(env, [25], [0.0], 0.25)
    speeds, _ = drive(env, 15)
    assert min(speeds) > 0.9, "it steers around instead of braking"
    assert gap_to_first_car(env) < 0, "the car is behind"


def test_scripted9_brakes_behind_a_row_of_cars_across_the_road():
    env = sim.RacerEnv(track="straight", traffic=5, action_set="9")
    env.reset(seed=0, options={"start_speed": 1.0})
    # 0.4 apart, each blocking centres within 0.24 of its own: no way through
    place_cars(env, [40] * 5, [-0.8, -0.4, 0.0, 0.4, 0.8], 0.25)
    speeds, _ = drive(env, 50)
    assert np.mean(speeds[25:]) == pytest.approx(0.25, abs=0.03), "it follows at their speed"
    assert gap_to_first_car(env) > 0, "behind them"


def test_scripted9_brakes_for_the_long_bend_of_the_hilly_track():
    """v4's 600 segments of curve +4 from segment 2115 (the 3-action driver leaves the road in
    it at top speed): entered at top speed, driven through at the bend's limit 0.75."""
    env = sim.RacerEnv(track="v4", action_set="9")
    first, count, curve = env.track.sections[10]
    assert (first, count, curve) == (2115, 600, 4.0)
    env.reset(seed=0, options={"start_position": (first - 60) / env.track.n_segments,
                               "start_speed": 1.0})
    speeds, segments = drive(env, 80)
    assert segments[-1] > first + count, "through the bend"
    in_bend = env.track.curve[segments] == curve  # its middle 200 segments, eased in and out
    assert in_bend.sum() > 20 and max(speeds[in_bend]) <= 0.75 + 0.04, (
        "at most one throttle decision above the limit 0.75")


def test_scripted9_needs_the_nine_actions(capsys):
    with pytest.raises(SystemExit):
        baselines.main(["--policy", "scripted9", "--track", "v4"])
    assert "--action-set 9" in capsys.readouterr().err


def test_start_check_counts_crashes_of_diverse_starts(capsys):
    calm = baselines.main(["--policy", "scripted9", "--action-set", "9", "--track", "straight",
                           "--start-check", "3", "--seed", "0"])
    assert calm == {"starts": 3, "crashes": 0, "by_cause": {}, "on_the_first_step": 0}
    wild = baselines.main(["--policy", "random", "--track", "v2", "--start-check", "3",
                           "--seed", "0", "--random-start-steps", "0"])
    assert wild == {"starts": 3, "crashes": 1, "by_cause": {"off_road": 1},
                    "on_the_first_step": 0}, "random steering leaves the road of v2 once"
    assert "diverse starts crashed within 3 s" in capsys.readouterr().out


def test_record_saves_the_driven_episodes_as_an_episodes_file(tmp_path, capsys):
    """scripted9 laps the 500-segment straight twice; the file holds both episodes from their
    reset frames, in the settings they were driven with, and each replays to its frames."""
    path = tmp_path / "demo.npz"
    results = baselines.main(["--policy", "scripted9", "--action-set", "9", "--track",
                              "straight", "--episodes", "2", "--seed", "4", "--eval-laps", "1",
                              "--obs-size", "36", "--record", str(path)])
    episodes, settings = recording.load_episodes(path)
    assert (settings["track"], settings["action_set"], settings["obs_width"],
            settings["max_laps"]) == ("straight", "9", 36, 1)
    assert [episode.reset["seed"] for episode in episodes] == [4, 5]
    assert all(episode.reset["options"] == {"random_start_steps": 10} for episode in episodes)
    assert [episode.lap_times() for episode in episodes] == [
        episode["lap_times"] for episode in results["episodes"]], "the evaluation's laps"
    assert [len(episode.lap_times()) for episode in episodes] == [1, 1]
    assert all(episode.truncated[-1] and not episode.terminated.any() for episode in episodes)
    steps = sum(episode.steps for episode in episodes)
    assert f"recorded 2 episodes, {steps} steps, 2 laps to {path}" in capsys.readouterr().out
    replayed = recording.replay(settings, episodes[1])
    np.testing.assert_array_equal(replayed.frames, episodes[1].frames)


def test_record_drives_diverse_starts_in_traffic_with_the_drivers_actions(tmp_path):
    path = tmp_path / "traffic.npz"
    baselines.main(["--policy", "scripted9", "--action-set", "9", "--track", "v4",
                    "--traffic", "200", "--sprites", "--episodes", "2", "--seed", "500",
                    "--eval-starts", "diverse", "--max-episode-steps", "8", "--obs-size", "36",
                    "--record", str(path)])
    episodes, settings = recording.load_episodes(path)
    assert (settings["traffic"], settings["sprites"], settings["max_steps"]) == (200, True, 8)
    for number, episode in enumerate(episodes):
        assert episode.reset["options"] == {"random_start_steps": 10,
                                            **plumbing.evaluation_start("diverse", 500 + number)}
        # the same start driven again: before each step scripted9 chooses the recorded action
        env = sim.RacerEnv(**settings)
        env.reset(seed=episode.reset["seed"], options=episode.reset["options"])
        chosen = []
        for action in episode.actions:
            chosen.append(baselines.scripted9_action(env))
            env.step(int(action))
        assert chosen == episode.actions.tolist(), f"episode {number}: not scripted9's actions"
        assert episode.steps == 8 and episode.truncated[-1]


def test_record_refuses_the_start_check_and_a_missing_folder(tmp_path, capsys):
    with pytest.raises(SystemExit):
        baselines.main(["--policy", "random", "--start-check", "2", "--record", "x.npz"])
    assert "--start-check drives none" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        baselines.main(["--policy", "random", "--record", str(tmp_path / "no" / "x.npz")])
    assert f"cannot record to {tmp_path / 'no' / 'x.npz'}: no folder {tmp_path / 'no'}" in (
        capsys.readouterr().err)
