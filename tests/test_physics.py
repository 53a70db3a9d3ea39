"""One physics update (original_game.md A5) against hand-computed answers (original_game.md A2,
A11)."""
from dataclasses import replace

import numpy as np
import pytest

from sim import physics as P
from sim.track import (KIND, MAX_SPEED, PLAYER_Z, SEGMENT_LENGTH, STEP, make_track)

FASTER = (False, False, True, False)
STRAIGHT = make_track("straight")


def at_segment(segment, **kwargs):
    """A player whose z (position + PLAYER_Z) lies 10 units into `segment`."""
    return P.PlayerState(position=segment * SEGMENT_LENGTH + 10 - PLAYER_Z, **kwargs)


def one_car(z, offset, speed, kind="CAR01"):
    return P.Traffic(z=np.array([float(z)]), offset=np.array([float(offset)]),
                     speed=np.array([float(speed)]), kind=np.array([KIND[kind]], dtype=np.int16))


def run(track, player, keys, steps, traffic=None):
    for _ in range(steps):
        P.step(track, player, traffic, keys)
    return player


def test_top_speed_after_five_seconds_of_throttle():
    player = run(STRAIGHT, P.PlayerState(), FASTER, 150)
    assert player.speed == pytest.approx(6000)  # accel = maxSpeed / 5 per second
    run(STRAIGHT, player, FASTER, 150)
    assert player.speed == pytest.approx(MAX_SPEED)
    run(STRAIGHT, player, FASTER, 10)
    assert player.speed == MAX_SPEED  # clamped


def test_braking_and_coasting_rates():
    player = run(STRAIGHT, P.PlayerState(speed=MAX_SPEED), (False, False, False, True), 30)
    assert player.speed == pytest.approx(MAX_SPEED / 2)  # braking: max -> 0 in 1 s
    run(STRAIGHT, player, (False, False, False, False), 60)
    assert player.speed == pytest.approx(MAX_SPEED / 2 - 2400)  # coasting: -maxSpeed/5 per s
    run(STRAIGHT, player, (False, False, False, True), 100)
    assert player.speed == 0  # clamped at 0


def test_off_road_slows_to_the_off_road_limit():
    player = run(STRAIGHT, P.PlayerState(x=1.5, speed=MAX_SPEED), FASTER, 300)
    # above 3000: +2400 - 6000 per second; at or below it the throttle wins again
    assert 3000 - 60 < player.speed <= 3000 + 40
    assert player.x == 1.5


def test_centrifugal_drift_on_a_plus_four_curve():
    v2 = make_track("v2")
    first, count, curve = v2.sections[6]  # curve(LONG, +4): hold at first+100 .. first+199
    assert curve == 4 and count == 300
    player = run(v2, at_segment(first + 110, speed=MAX_SPEED), FASTER, 20)
    assert player.x == pytest.approx(-2.4 * 20 / 60)  # 2.4 per second, outward (left)


def test_steering_rate_and_left_priority():
    player = run(STRAIGHT, P.PlayerState(speed=MAX_SPEED), (True, True, True, False), 15)
    assert player.x == pytest.approx(-0.5)  # 2 units per second at top speed; left wins
    assert player.steer == -1
    run(STRAIGHT, player, (False, True, True, False), 15)
    assert player.x == pytest.approx(0.0) and player.steer == 1


def test_lateral_clamp():
    player = run(STRAIGHT, P.PlayerState(x=2.9, speed=MAX_SPEED), (False, True, True, False), 30)
    assert player.x == 3


def test_position_moves_with_the_speed_before_acceleration():
    player = P.step(STRAIGHT, p := P.PlayerState(speed=6000.0), None, FASTER) or p
    assert player.position == pytest.approx(100.0) and player.speed == pytest.approx(6040.0)
    assert player.distance == pytest.approx(100.0)


def test_car_collision_sets_speed_and_position():
    car_z = 100 * SEGMENT_LENGTH + 50
    player = at_segment(100, speed=MAX_SPEED)
    traffic = one_car(car_z, 0.1, 5000.0)
    hit = P.step(STRAIGHT, player, traffic, FASTER)
    assert hit == "car"
    moved_car_z = car_z + 5000.0 * STEP
    assert traffic.z[0] == pytest.approx(moved_car_z)
    # speed after this step's throttle (12040) goes into car.speed^2 / speed; z becomes the car's
    assert player.speed == pytest.approx(5000.0 ** 2 / (MAX_SPEED + 40))
    assert player.position == pytest.approx(moved_car_z - PLAYER_Z)


def test_no_collision_with_a_faster_or_distant_car():
    assert P.step(STRAIGHT, at_segment(100, speed=4000.0), one_car(20050, 0.0, 5000.0), FASTER) is None
    assert P.step(STRAIGHT, at_segment(100, speed=MAX_SPEED), one_car(20050, 0.7, 5000.0),
                  FASTER) is None  # offsets 0.7 apart > (0.3 + 0.3) * 0.8 / 2


def test_sprite_collision_puts_the_player_back():
    track = replace(STRAIGHT, sprite_start=np.r_[np.zeros(101), np.ones(400)].astype(np.int64),
                    sprite_kind=np.array([KIND["BILLBOARD07"]], dtype=np.int16),
                    sprite_offset=np.array([-1.2]))
    player = at_segment(100, x=-1.5, speed=MAX_SPEED)
    assert P.step(track, player, None, FASTER) == "sprite"
    assert player.speed == MAX_SPEED / 5
    assert player.position == pytest.approx(100 * SEGMENT_LENGTH - PLAYER_Z)
    # the box lies outward of the offset: x = -1.1 is inside -1.2 - 1.1175 .. -1.2, plus 0.15
    assert P.step(track, at_segment(100, x=-1.1, speed=MAX_SPEED), None, FASTER) == "sprite"
    assert P.step(track, at_segment(100, x=-1.02, speed=MAX_SPEED), None, FASTER) is None


def test_lap_timing():
    player = P.PlayerState(speed=MAX_SPEED)
    run(STRAIGHT, player, FASTER, 504)
    assert player.lap == 0
    run(STRAIGHT, player, FASTER, 1)
    assert player.lap == 1 and player.lap_time == 0
    # the timer runs only while position > playerZ: steps 5..499 of the 500-step lap
    assert player.last_lap_time == pytest.approx(495 / 60)
    run(STRAIGHT, player, FASTER, 500)
    # later laps miss the completing step too: steps 506..999
    assert player.lap == 2 and player.last_lap_time == pytest.approx(494 / 60)


def test_car_swerves_around_a_slower_car_ahead():
    traffic = P.Traffic(z=np.array([50 * 200.0, 55 * 200.0]), offset=np.array([0.0, 0.1]),
                        speed=np.array([9000.0, 3000.0]),
                        kind=np.array([KIND["CAR01"], KIND["CAR02"]], dtype=np.int16))
    P.step(STRAIGHT, P.PlayerState(), traffic, FASTER)
    # i = 5 segments ahead; the blocker is right of the car, so it goes left
    assert traffic.offset[0] == pytest.approx(-1 / 5 * (9000 - 3000) / MAX_SPEED)
    assert traffic.offset[1] == 0.1


def test_car_swerves_around_the_player_and_drifts_back_on_road():
    traffic = P.Traffic(z=np.array([0.0, 100 * 200.0]), offset=np.array([0.0, 0.95]),
                        speed=np.array([9000.0, 4000.0]),
                        kind=np.array([KIND["CAR01"], KIND["TRUCK"]], dtype=np.int16))
    P.step(STRAIGHT, P.PlayerState(), traffic, FASTER)  # player in segment 4, speed 0
    assert traffic.offset[0] == pytest.approx(-1 / 4 * 9000 / MAX_SPEED)
    assert traffic.offset[1] == pytest.approx(0.85)


def test_make_traffic():
    v4 = P.make_traffic(make_track("v4"), np.random.default_rng(0), 2000)
    assert np.all(v4.z % SEGMENT_LENGTH == 0) and np.all((v4.z >= 0) & (v4.z < 6705 * 200))
    assert np.all(np.abs(v4.offset) < 0.8)
    semi = v4.kind == KIND["SEMI"]
    assert np.all((v4.speed[semi] >= 3000) & (v4.speed[semi] < 6000))
    assert np.all((v4.speed[~semi] >= 3000) & (v4.speed[~semi] < 9000))
    assert v4.speed[~semi].max() > 8000
    again = P.make_traffic(make_track("v4"), np.random.default_rng(0), 2000)
    np.testing.assert_array_equal(again.z, v4.z)


def test_increase_and_overlap():
    assert P.increase(150.0, 100.0, 200.0) == 50.0
    assert P.increase(50.0, -100.0, 200.0) == 150.0
    assert P.overlap(0.0, 2.0, 2.0, 2.0)  # touching counts
    assert not P.overlap(0.0, 2.0, 2.01, 2.0)
    assert P.overlap(0.0, 1.0, 0.9, 1.0, 1.2) and not P.overlap(0.0, 1.0, 0.9, 1.0, 0.8)


def test_traffic_moves_and_wraps():
    traffic = one_car(STRAIGHT.length - 10.0, 0.0, 6000.0)
    P.step(STRAIGHT, P.PlayerState(), traffic, FASTER)
    assert traffic.z[0] == pytest.approx(90.0)


def reference_update_cars(track, traffic, player_segment, player_x, player_speed, dt):
    """updateCars written out the slow obvious way, with this port's documented semantics:
    every car of the AI window looks 1..19 segments ahead (segments from before the update)
    at the player, then at the cars of that segment in creation order; offsets change car by
    car in creation order; then every car moves."""
    n = track.n_segments
    seg = [int(z // SEGMENT_LENGTH) for z in traffic.z]
    width = traffic.width
    for k in range(len(seg)):
        ahead = (seg[k] - player_segment) % n
        if not (ahead < P.DRAW_DISTANCE + P.AI_LOOKAHEAD or ahead >= n - P.AI_BEHIND):
            continue
        change = None
        for i in range(1, P.AI_LOOKAHEAD):
            s = (seg[k] + i) % n
            if (s == player_segment and traffic.speed[k] > player_speed
                    and P.overlap(player_x, 0.3, traffic.offset[k], width[k], 1.2)):
                change = (P.steer_direction(traffic.offset[k], player_x) / i
                          * (traffic.speed[k] - player_speed) / MAX_SPEED)
                break
            for j in range(len(seg)):
                if (seg[j] == s and traffic.speed[k] > traffic.speed[j]
                        and P.overlap(traffic.offset[k], width[k], traffic.offset[j], width[j], 1.2)):
                    change = (P.steer_direction(traffic.offset[k], traffic.offset[j]) / i
                              * (traffic.speed[k] - traffic.speed[j]) / MAX_SPEED)
                    break
            if change is not None:
                break
        if change is None:
            change = 0.1 if traffic.offset[k] < -0.9 else -0.1 if traffic.offset[k] > 0.9 else 0.0
        traffic.offset[k] += change
    traffic.z += dt * traffic.speed
    traffic.z[traffic.z >= track.length] -= track.length
    return [(z, o) for z, o in zip(traffic.z, traffic.offset)
            if int(z // SEGMENT_LENGTH) == player_segment]


@pytest.mark.parametrize("name, n_cars", [("straight", 60), ("v2", 200), ("easy", 40)])
def test_planned_car_updates_equal_the_reference(name, n_cars):
    """The fast update (a plan of which cars can steer, rebuilt every 12 updates) gives exactly
    the slow reference's offsets, positions and collision candidates."""
    track = make_track(name)
    rng = np.random.default_rng(0)
    fast = P.make_traffic(track, np.random.default_rng(1), n_cars)
    fast.offset *= 1.2  # some cars start beyond 0.9 and drift back
    slow = replace(fast, z=fast.z.copy(), offset=fast.offset.copy())
    player_z, steered = 10.0, 0
    for _ in range(400):
        player_z = (player_z + rng.uniform(0, 200)) % track.length
        if rng.random() < 0.05:  # a collision puts the player back within its segment
            player_z -= player_z % SEGMENT_LENGTH
        segment = int(player_z // SEGMENT_LENGTH)
        x, speed = rng.uniform(-1, 1), rng.uniform(0, MAX_SPEED)
        before = slow.offset.copy()
        here = P.update_cars(track, fast, segment, x, speed, STEP)
        expected = reference_update_cars(track, slow, segment, x, speed, STEP)
        steered += np.count_nonzero(slow.offset != before)
        np.testing.assert_array_equal(fast.z, slow.z)
        np.testing.assert_allclose(fast.offset, slow.offset, rtol=0, atol=1e-12)
        assert [(z, pytest.approx(o)) for z, o, _, _ in here] == expected
    assert steered > 50  # the scenario does exercise the AI


def test_start_clearance_is_the_lead_over_the_slowest_car_plus_its_braking_distance():
    assert P.start_clearance(0.0, 27) == 0 and P.start_clearance(0.25, 27) == 0, (
        "no car is slower than the player: nothing to clear")
    # lead 0.75 of a segment per update: 27 updates give 20.25, braking 0.75^2 / 2 s at 60
    # segments per second gives 16.875 more
    assert P.start_clearance(1.0, 27) == 38
    assert P.start_clearance(0.5, 27) == 9  # 6.75 + 1.875


def test_clear_ahead_moves_only_the_cars_in_reach():
    track = make_track("straight")
    n = track.n_segments
    segments = np.array([n - 1, 0, 5, 10, 11, 50])
    traffic = P.Traffic(z=segments * float(SEGMENT_LENGTH), offset=np.zeros(6),
                        speed=np.full(6, 3000.0), kind=np.zeros(6, dtype=np.int16))
    P.clear_ahead(track, traffic, 0, 10, np.random.default_rng(0))
    moved = traffic.z // SEGMENT_LENGTH
    assert moved[[0, 4, 5]].tolist() == [n - 1, 11, 50], "behind or beyond reach: kept"
    assert np.all((moved[1:4] > 10) & (moved[1:4] < n)), "to the rest of the lap"
    assert np.all(traffic.z % SEGMENT_LENGTH == 0), "at segment starts, like make_traffic"
    before = traffic.z.copy()
    P.clear_ahead(track, traffic, 0, 10, None)  # nothing in reach: no draw
    np.testing.assert_array_equal(traffic.z, before)
