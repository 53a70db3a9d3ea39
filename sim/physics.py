"""One physics update of JavaScript Racer v4 (original_game.md A5), for the player and the traffic.

`step(track, player, traffic, keys, dt)` follows the game's `update(dt)` in its exact order:
the player's segment is found before the move; the traffic moves (with its steering AI); the
player moves with the speed from before this step; steering (left wins over right); centrifugal
drift; throttle/brake/coast; off-road deceleration and roadside-sprite collisions; car
collisions (both against the segment found before the move); clamps; background rotation; lap
timing. The player is plain Python floats (numpy on scalars is slow); the traffic is numpy
arrays whose z for the next updates are tabled with the plan, and the Python steering AI runs
only for the few cars a _TrafficPlan (rebuilt every PLAN_STEPS updates from bounds on how far
anything can move) says can have a reason to steer. That is an exact shortcut: tests compare
it with a slow reference.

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
- The AI's overlap test is written |x1 - x2| <= (w1 + w2) * 1.2 / 2, the game's interval
  test rearranged (equal except for rounding exactly at the boundary).
- Collisions with roadside sprites are reported (the cs231n fork only flagged car collisions).
- The player's lateral clamp is v4's +-3 on every track (v1-v3 clamp at +-2), and the
  background rotates by v4's rule (curve x distance moved) on every track (v2 used speedPercent).
- The player's vertical bounce, random in the game, is not physics: the env draws it from its
  np_random into PlayerState.bounce before rendering, so frames are deterministic.
"""
from dataclasses import dataclass, field
import math

import numpy as np

from sim.track import (ACCEL, BRAKING, CARS, CENTRIFUGAL, DECEL, DRAW_DISTANCE, HILL_SPEED, KIND,
                       MAX_SPEED, OFF_ROAD_DECEL, OFF_ROAD_LIMIT, PLAYER_W, PLAYER_Z,
                       SEGMENT_LENGTH, SKY_SPEED, SPRITE_WIDTHS, STEP, TREE_SPEED, js_random_choice)

AI_LOOKAHEAD = 20  # the car AI looks at segments 1..19 ahead
AI_BEHIND = 20     # cars this many segments behind the player still steer (see Deviations)
PLAYER_X_LIMIT = 3.0
PLAN_STEPS = 48    # updates between rebuilds of the traffic plan (measured best of 24..72)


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
    last_lap_time: float = 0.0  # the last completed lap (s), 0.0 before the first
    distance: float = 0.0     # world units driven (sum of speed * dt), for evaluation


@dataclass
class Traffic:
    """The cars, one array entry per car, in creation order (possibly no cars)."""
    z: np.ndarray       # float64 (C,) in [0, track length)
    offset: np.ndarray  # float64 (C,) lateral, like PlayerState.x
    speed: np.ndarray   # float64 (C,) constant per car
    kind: np.ndarray    # int16 (C,) index into SPRITE_NAMES
    # physics' cache of which cars can matter soon (_TrafficPlan); set it to None after
    # editing the arrays by hand
    plan: "_TrafficPlan | None" = field(default=None, repr=False, compare=False)

    @property
    def width(self):
        """World width of each car in x units (sprite width x SPRITE_SCALE)."""
        return SPRITE_WIDTHS[self.kind]


def _cyclic_within(delta, lo, hi, n):
    """Whether the segment difference delta (mod n) can be read as one in [lo, hi] (arrays)."""
    return ((delta - lo) % n <= hi - lo) | (hi - lo >= n - 1)


class _TrafficPlan:
    """Which cars can matter to updateCars in the next `steps_left` updates, and how.

    Built every PLAN_STEPS updates from bounds on how far things can move meanwhile: the player
    moves at most one segment per update relative to its segment (a collision only puts it back
    within its segment), a car dz = speed * dt. With those bounds:
    - `steering`: cars that can be in the AI window and can meet a reason to steer (the player
      within 1..19 segments ahead, |offset| > 0.9, or a slower car within 1..19 segments ahead
      that overlaps it now or can move sideways), each with its speed, width and possible
      blockers (slower cars that can come within 1..19 segments ahead of it), in creation
      order. All other cars' offsets provably stay unchanged for these updates.
    - `close`: cars that can end an update in the player's segment (collision candidates).
    Everything is indexed into `index` (global car ids, ascending = creation order).
    """

    def __init__(self, track, traffic, player_segment, dt, previous=None):
        n = track.n_segments
        steps = PLAN_STEPS
        if previous is not None and previous.dt == dt:  # car speeds never change
            self.dz = previous.dz
            player_margin, car_margin = previous.margins
        else:
            self.dz = traffic.speed * dt
            top = float(traffic.speed.max()) * dt / SEGMENT_LENGTH  # segments per update
            spread = top - float(traffic.speed.min()) * dt / SEGMENT_LENGTH
            player_margin = math.ceil(steps * (1 + top)) + 2
            car_margin = math.ceil(steps * spread) + 2
        self.margins = player_margin, car_margin
        # the only cars that can be in the AI window or within 1..19 segments ahead of one
        # (few whole-array operations: they dominate the cost of a plan; m.nonzero()[0] is
        # np.flatnonzero without its Python wrapper)
        z = traffic.z
        lo = -AI_BEHIND - player_margin - car_margin
        hi = DRAW_DISTANCE + 2 * AI_LOOKAHEAD + player_margin + car_margin
        pool = ((((z - (player_segment + lo) * SEGMENT_LENGTH) % track.length
                  < (hi - lo + 1) * SEGMENT_LENGTH).nonzero()[0]) if hi - lo < n - 1
                else np.arange(len(z)))
        seg = (z[pool] // SEGMENT_LENGTH).astype(np.int64)
        ahead = (seg - player_segment) % n
        speed = traffic.speed[pool]
        window = _cyclic_within(ahead, -AI_BEHIND - player_margin,
                                DRAW_DISTANCE + AI_LOOKAHEAD - 1 + player_margin, n)
        close = _cyclic_within(ahead, -1 - player_margin, 1 + player_margin, n)
        # Per step the player's z changes by at most one segment either way and a car's by
        # c = speed * dt (in segments), so the player, now r segments ahead of a car, can be
        # 1..19 ahead of it within `steps` updates only if -1 - steps(1 - c) <= r <= 21 + steps(1 + c)
        # (the extra 1 covers rounding z down to segments).
        c = speed * (dt / SEGMENT_LENGTH)
        meets_player = _cyclic_within(-ahead, -1 - steps * (1 - c),
                                      AI_LOOKAHEAD + 1 + steps * (1 + c), n)
        candidates = window.nonzero()[0]
        # blocks[k, j]: pool car j is slower than candidate k and can come within 1..19 segments
        # ahead of it: k closes a gap g by (c_k - c_j) per update, so g <= 21 + steps (c_k - c_j)
        closing = c[candidates, None] - c[None, :]
        blocks = (closing > 0) & ((seg[None, :] - seg[candidates, None]) % n
                                  <= AI_LOOKAHEAD + 1 + steps * closing)
        offset = traffic.offset[pool]
        width = SPRITE_WIDTHS[traffic.kind[pool]]
        reason = meets_player[candidates] | (np.abs(offset[candidates]) > 0.9)
        # A candidate with no reason now (no player in reach, |offset| <= 0.9, no blocker
        # overlapping it) keeps its offset until one of its blockers moves sideways, so only
        # those linked to a car with a reason can steer: grow that set to its fixed point.
        overlapping = blocks & (np.abs(offset[candidates, None] - offset[None, :])
                                <= (width[candidates, None] + width[None, :]) * 0.6)
        steering = reason | np.logical_or.reduce(overlapping, axis=1)
        count = np.count_nonzero(steering)
        while True:  # add the candidates blocked by a steering one (its column of blocks)
            steering |= np.logical_or.reduce(blocks[:, candidates[steering]], axis=1)
            before, count = count, np.count_nonzero(steering)
            if count == before:
                break
        involved = close.copy()
        involved[candidates[steering]] = True
        involved |= np.logical_or.reduce(blocks[steering], axis=0)
        members = involved.nonzero()[0]  # positions in pool, ascending = creation order
        position = dict(zip(members.tolist(), range(len(members))))
        self.index = pool[members]
        self.cars = self.index.tolist()
        # the involved cars' constants and offsets as Python floats (offsets kept in step
        # with the array: only update_cars changes them)
        self.offsets = traffic.offset[self.index].tolist()
        self.speeds = traffic.speed[self.index].tolist()
        self.widths = SPRITE_WIDTHS[traffic.kind[self.index]].tolist()
        # (car, speed, width, blockers) of each steering car
        self.steering = [(position[k], self.speeds[position[k]], self.widths[position[k]], [])
                         for k in candidates[steering].tolist()]
        for row, j in zip(*(a.tolist() for a in blocks[steering].nonzero())):
            self.steering[row][3].append(position[j])  # row-major: creation order per car
        self.close = [position[k] for k in close.nonzero()[0].tolist()]
        # every car's z after 0..steps updates, row by row: one sequential accumulate makes
        # the same float additions as moving the cars update by update; the few cars that
        # pass the end of the track (z only grows) are redone from where they wrap
        self.z_table = table = np.empty((steps + 1, len(z)))
        table[0] = z
        table[1:] = self.dz
        np.add.accumulate(table, axis=0, out=table)
        for car in (table[-1] >= track.length).nonzero()[0].tolist():
            column = table[:, car]
            crossed = (column >= track.length).nonzero()[0]
            while len(crossed):
                rest = np.full(steps + 1 - crossed[0], self.dz[car])
                rest[0] = column[crossed[0]] - track.length
                column[crossed[0]:] = np.add.accumulate(rest)
                crossed = (column >= track.length).nonzero()[0]
        # the involved cars' segments as Python numbers for the AI loop (their z only matters
        # in a collision test, so update_cars reads it from the table then)
        self.seg_rows = (table[:, self.index] // SEGMENT_LENGTH).tolist()
        self.dt = dt
        self.steps_left = steps


def make_traffic(track, rng, n_cars):
    """The game's resetCars (original_game.md A7) drawn from a numpy Generator."""
    u = rng.random((n_cars, 5))
    kind = js_random_choice(CARS, u[:, 3]).astype(np.int16)
    semi = kind == KIND["SEMI"]
    return Traffic(
        z=np.floor(u[:, 2] * track.n_segments) * SEGMENT_LENGTH,
        offset=u[:, 0] * js_random_choice((-0.8, 0.8), u[:, 1]),
        speed=MAX_SPEED / 4 + u[:, 4] * MAX_SPEED / np.where(semi, 4, 2),
        kind=kind,
    )


SLOWEST_CAR = 0.25  # make_traffic's lowest speed, as a fraction of max speed


def start_clearance(start_speed, uncontrolled_updates):
    """Segments ahead of a player starting at start_speed (a fraction of max speed) that must
    hold no car for braking alone to avoid every car: the player's lead over the slowest car
    during `uncontrolled_updates` physics updates (the reset's throttle frames and the first
    decision) plus the braking distance from that lead speed, at BRAKING (max speed per
    second): 30 d^2 segments for a speed difference d. 0 when no car is slower."""
    lead = max(0.0, start_speed - SLOWEST_CAR)
    return math.ceil(uncontrolled_updates * lead + lead * lead / 2 / STEP)


def clear_ahead(track, traffic, player_segment, segments, rng):
    """Move every car within `segments` segments ahead of player_segment (its own segment
    included) to a segment drawn uniformly from the rest of the lap, in place (`traffic.plan`
    is reset); nothing is drawn when no car is there."""
    n = track.n_segments
    ahead = (traffic.z // SEGMENT_LENGTH - player_segment) % n <= segments
    count = int(ahead.sum())
    if count:
        free = rng.integers(n - segments - 1, size=count)
        traffic.z[ahead] = (player_segment + segments + 1 + free) % n * SEGMENT_LENGTH
        traffic.plan = None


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
    """updateCars + updateCarOffset (original_game.md A5.1) for one step; moves `traffic`
    (offsets in place; z becomes the next row of the plan's table). The steering AI (in Python)
    runs for the cars of the AI window (see Deviations) that a _TrafficPlan, rebuilt every
    PLAN_STEPS updates, says can have a reason to steer; for all other cars it would return 0.
    Returns the cars in the player's segment after the move as (z, offset, speed, width) tuples,
    in creation order, for the collision test.
    """
    plan = traffic.plan
    if plan is None or plan.steps_left == 0 or plan.dt != dt:
        plan = traffic.plan = _TrafficPlan(track, traffic, player_segment, dt, plan)
    done = PLAN_STEPS - plan.steps_left  # updates since the plan was built
    plan.steps_left -= 1
    n = track.n_segments
    offsets, speeds, widths, segs = plan.offsets, plan.speeds, plan.widths, plan.seg_rows[done]
    moved = []
    lookahead = AI_LOOKAHEAD  # locals: this loop is the hot spot of traffic
    window_end, behind_from = DRAW_DISTANCE + AI_LOOKAHEAD, n - AI_BEHIND
    # creation order: later cars see earlier cars' new offsets
    for k, speed, width, blockers in plan.steering:
        segment = segs[k]
        ahead = (segment - player_segment) % n
        if window_end <= ahead < behind_from:
            continue
        offset = offsets[k]
        # the nearest obstacle 1..19 segments ahead; the player before the cars of its segment
        nearest = -ahead % n
        if (0 < nearest < lookahead and speed > player_speed
                and abs(player_x - offset) <= (PLAYER_W + width) * 0.6):
            obstacle_x, obstacle_speed = player_x, player_speed
        else:
            nearest = lookahead
        for j in blockers:  # all slower than this car
            i = (segs[j] - segment) % n
            if 0 < i < nearest and abs(offset - offsets[j]) <= (width + widths[j]) * 0.6:
                nearest, obstacle_x, obstacle_speed = i, offsets[j], speeds[j]
        if nearest < lookahead:
            offsets[k] = offset + (steer_direction(offset, obstacle_x) / nearest
                                   * (speed - obstacle_speed) / MAX_SPEED)
        elif offset < -0.9:
            offsets[k] = offset + 0.1
        elif offset > 0.9:
            offsets[k] = offset - 0.1
        else:
            continue
        moved.append(k)
    for k in moved:
        traffic.offset[plan.cars[k]] = offsets[k]
    traffic.z = zs = plan.z_table[done + 1]  # every car moved (a row of the plan's table)
    segs = plan.seg_rows[done + 1]
    cars_here = []
    for k in plan.close:
        if segs[k] == player_segment:
            cars_here.append((float(zs[plan.cars[k]]), offsets[k], speeds[k], widths[k]))
    return cars_here


def step(track, player, traffic, keys, dt=STEP):
    """Advance the game by one update of `dt` seconds (original_game.md A5, in order); mutates
    `player` and `traffic`. keys = (left, right, faster, slower) booleans. Returns None, "car"
    or "sprite"."""
    left, right, faster, slower = keys
    length = track.length
    position, x, speed = player.position, player.x, player.speed
    segment = int((position + PLAYER_Z) // SEGMENT_LENGTH) % track.n_segments
    curve = track.curve_list[segment]
    speed_percent = speed / MAX_SPEED
    dx = dt * 2 * speed_percent
    start_position = position

    cars_here = ()
    if traffic is not None and traffic.z.size:
        cars_here = update_cars(track, traffic, segment, x, speed, dt)

    position += dt * speed  # = increase(position, dt * speed, length): 0 <= dt * speed <= 200
    if position >= length:
        position -= length
    player.distance += dt * speed
    if left:
        x -= dx
    elif right:
        x += dx
    x -= dx * speed_percent * curve * CENTRIFUGAL
    if faster:
        speed += ACCEL * dt
    elif slower:
        speed += BRAKING * dt
    else:
        speed += DECEL * dt

    collision = None
    if x < -1 or x > 1:
        if speed > OFF_ROAD_LIMIT:
            speed += OFF_ROAD_DECEL * dt
        first, last = track.sprite_start[segment:segment + 2].tolist()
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

    if x < -PLAYER_X_LIMIT:
        x = -PLAYER_X_LIMIT
    elif x > PLAYER_X_LIMIT:
        x = PLAYER_X_LIMIT
    if speed < 0:
        speed = 0.0
    elif speed > MAX_SPEED:
        speed = MAX_SPEED

    turned = curve * (position - start_position) / SEGMENT_LENGTH
    if turned:  # the background turns only on curves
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
