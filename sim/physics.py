"""One physics update of JavaScript Racer v4 (spec A5), for the player and the traffic.

`step(track, player, traffic, keys, dt)` follows the game's `update(dt)` in its exact order:
the player's segment is found before the move; the traffic moves (with its steering AI); the
player moves with the speed from before this step; steering (left wins over right); centrifugal
drift; throttle/brake/coast; off-road deceleration and roadside-sprite collisions; car
collisions (both against the segment found before the move); clamps; background rotation; lap
timing. The player is plain Python floats (numpy on scalars is slow); the traffic is numpy
arrays, with the Python steering AI run only for the cars near the player.

Deviations from JavaScript Racer:
- The car steering AI (updateCarOffset) runs only for cars from AI_BEHIND (20) segments behind
  the player to DRAW_DISTANCE + 19 segments ahead; all other cars only move along z and keep
  their lateral offset. The game skips the AI only for cars more than DRAW_DISTANCE (300)
  segments ahead (an optimisation of its own) and still steers every car behind the player;
  those cars are never drawn and can reach the player only by lapping it from far behind.
- Within one update the AI sees every car's segment from before the update (the game moves cars
  one by one, so later cars see earlier cars already moved), and the cars of a segment are
  visited in creation order (the game's per-segment lists are in order of arrival). Lateral
  offsets are still updated car by car in creation order, as in the game.
- Collisions with roadside sprites are reported (the cs231n fork only flagged car collisions).
- The player's lateral clamp is v4's +-3 on every track (v1-v3 clamp at +-2), and the
  background rotates by v4's rule (curve x distance moved) on every track (v2 used speedPercent).
- The player's vertical bounce, random in the game, is not physics: the env draws it from its
  np_random into PlayerState.bounce before rendering, so frames are deterministic.
"""
from dataclasses import dataclass, field

import numpy as np

from sim.track import (ACCEL, BREAKING, CARS, CENTRIFUGAL, DECEL, DRAW_DISTANCE, HILL_SPEED, KIND,
                       MAX_SPEED, OFF_ROAD_DECEL, OFF_ROAD_LIMIT, PLAYER_W, PLAYER_Z,
                       SEGMENT_LENGTH, SKY_SPEED, SPRITE_WIDTHS, STEP, TREE_SPEED, js_random_choice)

AI_LOOKAHEAD = 20  # the car AI looks at segments 1..19 ahead
AI_BEHIND = 20     # cars this many segments behind the player still steer (see Deviations)
PLAYER_X_LIMIT = 3
NEAR_REFRESH_STEPS = 12       # how often the set of possibly-near cars is recomputed
REFRESH_MARGIN_PER_STEP = 2   # segments the player can move relative to a car per update


@dataclass
class PlayerState:
    """The player and camera; everything the renderer needs. Starts as the game's reset()."""
    position: float = 0.0     # camera z in [0, track length); the player is at position + PLAYER_Z
    x: float = 0.0            # lateral, road edges at +-1
    speed: float = 0.0
    steer: int = 0            # -1 left held, +1 right held, 0 otherwise
    sky_offset: float = 0.0   # background rotation of each layer, in [0, 1)
    hill_offset: float = 0.0
    tree_offset: float = 0.0
    bounce: float = 0.0       # vertical bounce in units of "resolution" pixels (set by the env)
    lap: int = 0              # laps completed
    lap_time: float = 0.0     # the game's currentLapTime (s)
    last_lap_time: float | None = None
    distance: float = 0.0     # world units driven (sum of speed * dt), for evaluation


@dataclass
class Traffic:
    """The cars, one array entry per car, in creation order (possibly no cars)."""
    z: np.ndarray       # float64 (C,) in [0, track length)
    offset: np.ndarray  # float64 (C,) lateral, like PlayerState.x
    speed: np.ndarray   # float64 (C,) constant per car
    kind: np.ndarray    # int16 (C,) index into SPRITE_NAMES
    # physics' cache of the cars that may be near the player (see update_cars); None = rebuild
    near: "_NearCars | None" = field(default=None, repr=False, compare=False)

    @property
    def width(self):
        """World width of each car in x units (sprite width x SPRITE_SCALE)."""
        return SPRITE_WIDTHS[self.kind]


class _NearCars:
    """The cars that can come within the AI window in the next `steps_left` updates.

    Relative to the player a car moves at most REFRESH_MARGIN_PER_STEP segments per update
    (the player's one segment, plus up to one more when a collision puts the player back),
    so a window widened by that much per update stays a superset for `steps_left` updates.
    """

    def __init__(self, track, traffic, player_segment, dt):
        n = track.n_segments
        margin = NEAR_REFRESH_STEPS * REFRESH_MARGIN_PER_STEP
        ahead = (traffic.z // SEGMENT_LENGTH - player_segment) % n
        keep = (ahead < DRAW_DISTANCE + AI_LOOKAHEAD + margin) | (ahead >= n - AI_BEHIND - margin)
        self.index = np.flatnonzero(keep)
        self.speeds = traffic.speed[self.index].tolist()
        self.widths = SPRITE_WIDTHS[traffic.kind[self.index]].tolist()
        self.dt = dt
        self.dz = traffic.speed * dt
        self.dz_list = self.dz[self.index].tolist()
        self.steps_left = NEAR_REFRESH_STEPS
        # whether any car can pass the end of the track before the next rebuild
        self.may_wrap = bool(np.any(traffic.z + NEAR_REFRESH_STEPS * self.dz >= track.length))


def make_traffic(track, rng, n_cars):
    """The game's resetCars (spec A7) drawn from a numpy Generator."""
    u = rng.random((n_cars, 5))
    kind = js_random_choice(CARS, u[:, 3]).astype(np.int16)
    semi = kind == KIND["SEMI"]
    return Traffic(
        z=np.floor(u[:, 2] * track.n_segments) * SEGMENT_LENGTH,
        offset=u[:, 0] * js_random_choice((-0.8, 0.8), u[:, 1]),
        speed=MAX_SPEED / 4 + u[:, 4] * MAX_SPEED / np.where(semi, 4, 2),
        kind=kind,
    )


def increase(start, inc, maximum):
    """start + inc wrapped into [0, maximum) (the game's Util.increase)."""
    result = start + inc
    while result >= maximum:
        result -= maximum
    while result < 0:
        result += maximum
    return result


def overlap(x1, w1, x2, w2, percent=1.0):
    """Whether [x1 -+ w1*percent/2] and [x2 -+ w2*percent/2] touch or overlap (Util.overlap)."""
    half = percent / 2
    return not (x1 + w1 * half < x2 - w2 * half or x1 - w1 * half > x2 + w2 * half)


def steer_direction(car_offset, obstacle_x):
    """Which way a car swerves around an obstacle at obstacle_x: inward near the edges."""
    if obstacle_x > 0.5:
        return -1
    if obstacle_x < -0.5:
        return 1
    return 1 if car_offset > obstacle_x else -1


def update_cars(track, traffic, player_segment, player_x, player_speed, dt):
    """updateCars + updateCarOffset (spec A5.1) for one step; moves `traffic` in place.

    All z move with one numpy add. The Python steering AI runs only for the cars in the AI
    window (see Deviations), found among a cached superset of candidates that is rebuilt every
    NEAR_REFRESH_STEPS updates. Returns the cars in the player's segment after the move as
    (z, offset, speed, width) tuples, in creation order, for the collision test.
    """
    near = traffic.near
    if near is None or near.steps_left == 0 or near.dt != dt:
        near = traffic.near = _NearCars(track, traffic, player_segment, dt)
    near.steps_left -= 1
    n = track.n_segments
    length = track.length
    candidates = near.index
    zs = traffic.z[candidates].tolist()
    # the cars inside the AI window, as positions into the candidate lists, in creation order
    cars, segs, rel = [], [], []
    for c, z in enumerate(zs):
        segment = int(z // SEGMENT_LENGTH)
        ahead = (segment - player_segment) % n
        if ahead < DRAW_DISTANCE + AI_LOOKAHEAD or ahead >= n - AI_BEHIND:
            cars.append(c)
            segs.append(segment)
            rel.append(ahead)
    offsets = speeds = widths = ()
    if cars:
        all_offsets = traffic.offset[candidates].tolist()
        offsets = [all_offsets[c] for c in cars]
        speeds = [near.speeds[c] for c in cars]
        widths = [near.widths[c] for c in cars]
        if _steer_cars(segs, rel, offsets, speeds, widths, n, player_segment, player_x,
                       player_speed):
            traffic.offset[candidates[cars]] = offsets
    traffic.z += near.dz
    if near.may_wrap:
        np.subtract(traffic.z, length, out=traffic.z, where=traffic.z >= length)
    cars_here = []
    for k, ahead in enumerate(rel):
        # a car moves less than one segment per update: only these two segments can arrive
        if ahead == 0 or ahead == n - 1:
            z = zs[cars[k]] + near.dz_list[cars[k]]
            if z >= length:
                z -= length
            if int(z // SEGMENT_LENGTH) == player_segment:
                cars_here.append((z, offsets[k], speeds[k], widths[k]))
    return cars_here


def _steer_cars(segs, rel, offsets, speeds, widths, n, player_segment, player_x, player_speed):
    """updateCarOffset for each car of the AI window, in creation order; updates `offsets` in
    place (later cars see earlier cars' new offsets, as in the game) and says whether any moved.

    A car swerves around the nearest slower obstacle overlapping it (at 1.2 x the widths) 1..19
    segments ahead, the player being checked before the cars of its segment; otherwise it drifts
    back towards the road by 0.1 when |offset| > 0.9. Overlap is |x1 - x2| <= (w1 + w2) * 0.6,
    the game's interval test rearranged.
    """
    count = len(segs)
    order = sorted(range(count), key=rel.__getitem__)  # stable: creation order within a segment
    rank = [0] * count
    for r, k in enumerate(order):
        rank[k] = r
    moved = False
    for k in range(count):
        speed, offset, width, segment = speeds[k], offsets[k], widths[k], segs[k]
        blocker_i = (player_segment - segment) % n
        if (0 < blocker_i < AI_LOOKAHEAD and speed > player_speed
                and abs(player_x - offset) <= (PLAYER_W + width) * 0.6):
            blocker_x, blocker_speed = player_x, player_speed
        else:
            blocker_i = AI_LOOKAHEAD
        for hop in range(1, count):
            j = order[(rank[k] + hop) % count]
            i = (segs[j] - segment) % n
            if i >= blocker_i:  # sorted by distance: nothing nearer follows
                break
            if i and speed > speeds[j] and abs(offset - offsets[j]) <= (width + widths[j]) * 0.6:
                blocker_i, blocker_x, blocker_speed = i, offsets[j], speeds[j]
                break
        if blocker_i < AI_LOOKAHEAD:
            change = steer_direction(offset, blocker_x) / blocker_i * (speed - blocker_speed) / MAX_SPEED
        elif offset < -0.9:
            change = 0.1
        elif offset > 0.9:
            change = -0.1
        else:
            continue
        offsets[k] = offset + change
        moved = True
    return moved


def step(track, player, traffic, keys, dt=STEP):
    """Advance the game by one update of `dt` seconds (spec A5, in order); mutates `player` and
    `traffic`. keys = (left, right, faster, slower) booleans. Returns None, "car" or "sprite"."""
    left, right, faster, slower = keys
    length = track.length
    position, x, speed = player.position, player.x, player.speed
    segment = int((position + PLAYER_Z) // SEGMENT_LENGTH) % track.n_segments
    curve = track.curve_list[segment]
    speed_percent = speed / MAX_SPEED
    dx = dt * 2 * speed_percent
    start_position = position

    cars_here = ()
    if traffic is not None and len(traffic.z):
        cars_here = update_cars(track, traffic, segment, x, speed, dt)

    position = increase(position, dt * speed, length)
    player.distance += dt * speed
    if left:
        x -= dx
    elif right:
        x += dx
    x -= dx * speed_percent * curve * CENTRIFUGAL
    if faster:
        speed += ACCEL * dt
    elif slower:
        speed += BREAKING * dt
    else:
        speed += DECEL * dt

    collision = None
    if x < -1 or x > 1:
        if speed > OFF_ROAD_LIMIT:
            speed += OFF_ROAD_DECEL * dt
        first, last = track.sprite_start[segment], track.sprite_start[segment + 1]
        for offset, kind in zip(track.sprite_offset[first:last].tolist(),
                                track.sprite_kind[first:last].tolist()):
            width = SPRITE_WIDTHS[kind]
            # the collision box lies outward from the sprite's anchor
            centre = offset + (width / 2 if offset > 0 else -width / 2)
            if overlap(x, PLAYER_W, centre, width):
                speed = MAX_SPEED / 5
                position = increase(segment * SEGMENT_LENGTH, -PLAYER_Z, length)
                collision = "sprite"
                break
    for car_z, car_offset, car_speed, car_width in cars_here:
        if speed > car_speed and overlap(x, PLAYER_W, car_offset, car_width, 0.8):
            speed = car_speed * car_speed / speed
            position = increase(car_z, -PLAYER_Z, length)
            collision = "car"
            break

    x = min(max(x, -PLAYER_X_LIMIT), PLAYER_X_LIMIT)
    speed = min(max(speed, 0.0), MAX_SPEED)

    turned = curve * (position - start_position) / SEGMENT_LENGTH
    player.sky_offset = increase(player.sky_offset, SKY_SPEED * turned, 1)
    player.hill_offset = increase(player.hill_offset, HILL_SPEED * turned, 1)
    player.tree_offset = increase(player.tree_offset, TREE_SPEED * turned, 1)

    if position > PLAYER_Z:
        if player.lap_time and start_position < PLAYER_Z:
            player.last_lap_time = player.lap_time
            player.lap_time = 0.0
            player.lap += 1
        else:
            player.lap_time += dt

    player.position, player.x, player.speed = position, x, speed
    player.steer = -1 if left else (1 if right else 0)
    return collision
