"""Baselines for the results table, measured with the trainer's own evaluation (drive_episodes).

    python experiments/baselines.py --policy random   --episodes 10 --seed 3 --json results/baseline_random.json
    python experiments/baselines.py --policy scripted --episodes 10 --seed 3 --json results/baseline_scripted.json

Every option after --policy is a dqn_racer.py flag (track, traffic, --random-start-steps,
--eval-laps, --gif, ...), so a baseline and a trained agent are evaluated identically.

- random: uniformly random actions: the lower bound.
- scripted: a look-ahead driver that reads the simulator's state, not pixels: the upper
  reference. Every agent step (0.2 s) it steers toward a target lateral position proportional
  to the mean curvature of the next LOOKAHEAD segments (clamped to +-TARGET_LIMIT, with a small
  dead band), using only faster+left, faster+right and faster. At top speed the outward drift on
  a +4 curve (2.4/s) exceeds the steering rate (2.0/s), so staying centred fails: the car must
  be on the inside before the bend, which is what this driver does.
- scripted9 (needs --action-set 9; it brakes): a model-predictive driver that reads the
  simulator's state. Every agent step it rolls out 5 speed caps x 25 lateral targets for 3 s
  with the physics' own equations: the speed from braking in time for each bend's limit (the
  speed at which steering still beats the outward drift), the lateral path from the steering
  decisions toward the target, the cars from the game's steering AI run on a copy of them.
  It takes the first action of the cheapest plan that crashes neither into a car nor off the
  road (more speed and a target on the inside of the bend are cheaper). Hills do not enter the
  physics, so it ignores them.

    python experiments/baselines.py --policy scripted9 --track v4 --action-set 9 --episodes 10 --seed 200 --json results/baseline_scripted9_v4.json

--start-check N drives N diverse starts (random segment, x and speed) for 3 s each instead and
counts the crashes: whether the world gives a driver a fair chance from such starts.

--record FILE.npz saves the episodes driven as an episodes file (sim.recording: every frame from
the reset on, the actions, rewards and the env's settings), the format of
`python -m sim.play --record`: demonstrations for any track, e.g.

    python experiments/baselines.py --policy scripted9 --action-set 9 --track v4 --episodes 10 --seed 500 --eval-laps 1 --record v4_demo.npz
"""
import argparse
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import dqn_racer  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402
from sim.env import SECONDS_PER_STEP  # noqa: E402
from sim.physics import AI_LOOKAHEAD, Traffic, update_cars  # noqa: E402
from sim.recording import RecordEpisodes, check_destination, save_episodes  # noqa: E402
from sim.track import CENTRIFUGAL, MAX_SPEED, PLAYER_W, PLAYER_Z, SEGMENT_LENGTH, STEP  # noqa: E402

LOOKAHEAD = 20       # segments ahead whose mean curve sets the target
TARGET_GAIN = 0.2    # target x per unit of mean curve: a +4 bend -> x 0.8, clamped to 0.6
TARGET_LIMIT = 0.6   # stay inside the terminal bound 0.8
DEAD_BAND = 0.05     # no steering within this distance of the target


def scripted_target_x(curve, player_segment):
    """The lateral position the look-ahead driver aims for: the inside of the coming bend."""
    ahead = (player_segment + np.arange(1, LOOKAHEAD + 1)) % len(curve)
    return float(np.clip(TARGET_GAIN * curve[ahead].mean(), -TARGET_LIMIT, TARGET_LIMIT))


def action_index(env, left, right):
    """The index of faster (+ left / right) in the env's action set."""
    return env.unwrapped.action_keys.index((left, right, True, False))


def bend_target(env):
    """scripted_target_x for the env's player right now."""
    sim_env = env.unwrapped
    segment = int((sim_env.player.position + PLAYER_Z) // SEGMENT_LENGTH)
    return scripted_target_x(sim_env.track.curve, segment)


def steer_toward(env, target):
    """The action that moves the player toward lateral position `target` (with the dead band)."""
    x = env.unwrapped.player.x
    if x < target - DEAD_BAND:
        return action_index(env, False, True)
    if x > target + DEAD_BAND:
        return action_index(env, True, False)
    return action_index(env, False, False)


def scripted_policy(state, env):
    return steer_toward(env, bend_target(env)), None


# --- scripted9: a model-predictive driver over the 9 actions ---
# Units: speed s as a fraction of max speed (one segment per physics update at s = 1), x in road
# half-widths, time in s of game time. sim.physics.step, per update of dt: x moves 2 s dt by
# steering and 2 s^2 curve CENTRIFUGAL dt outward on a bend; faster +0.2 dt, coast -0.2 dt,
# brake -1.0 dt in s. Hills do not enter the physics, so the driver does not read them.
UPDATES_PER_DECISION = round(SECONDS_PER_STEP / STEP)  # 12
HOLD_MARGIN = 0.9         # drive bends at 90% of the speed steering can hold
SPEED_LOOKAHEAD = 60      # segments of bends the speed plan looks at (braking 1 -> 0 takes 30)
PLAN_DECISIONS = 15       # decisions (3 s) each candidate plan is rolled out for
SPEED_CAPS = (1.0, 0.8, 0.6, 0.4, 0.2)  # each plan drives at most this speed ...
LATERAL_TARGETS = np.linspace(-0.6, 0.6, 25)  # ... toward one of these x
X_MARGIN = 0.05           # plans keep |x| below the terminal bound by this much
CAR_MARGIN = 0.05         # plans keep this much more than the collision test's lateral gap
SPEED_WEIGHT = 5.0        # cost of a plan per unit of speed cap given up (vs. 1 per unit of x)


def curve_speed_limit(curve):
    """The fastest speed (fraction of max) at which full steering still beats the outward drift
    of a bend of this curve, times HOLD_MARGIN: 2 s >= 2 CENTRIFUGAL |c| s^2."""
    curve = np.abs(np.asarray(curve, dtype=float))
    with np.errstate(divide="ignore"):
        return np.minimum(1.0, HOLD_MARGIN / (CENTRIFUGAL * curve))


def bend_speed(curve, player_segment, speed):
    """The speed now from which braking (after one decision at `speed`) meets every bend limit of
    the next SPEED_LOOKAHEAD segments: s^2 <= limit^2 + 2 a d, a = 1 / s (BRAKING), d in s of
    travel at s = 1 (segments * STEP)."""
    ahead = np.arange(SPEED_LOOKAHEAD + 1)
    limits = curve_speed_limit(curve[(player_segment + ahead) % len(curve)])
    room = np.maximum(0.0, ahead - speed * UPDATES_PER_DECISION) * STEP
    return float(np.min(np.sqrt(limits ** 2 + 2 * room)))


def throttle_for(speed, limit):
    """(faster, slower): the fastest of faster / coast / brake that stays at or below limit
    after one decision (faster +0.04 up to max speed, coast -0.04, brake -0.2 of max speed per
    0.2 s)."""
    if min(1.0, speed + 0.2 * SECONDS_PER_STEP) <= limit:
        return True, False
    if speed - 0.2 * SECONDS_PER_STEP <= limit:
        return False, False
    return False, True


def speed_profile(curve, player_z, speed, cap):
    """Roll the speed out for PLAN_DECISIONS decisions, each taking throttle_for(speed,
    min(cap, bend_speed)), by the physics' rules. Returns per update: the distance travelled
    before it (world units), the speed moving in it, the speed after it, the curve it sees,
    and the first decision's (faster, slower)."""
    n = len(curve)
    travelled, moving, after, curves = [], [], [], []
    distance = 0.0
    for decision in range(PLAN_DECISIONS):
        segment = int((player_z + distance) // SEGMENT_LENGTH) % n
        keys = throttle_for(speed, min(cap, bend_speed(curve, segment, speed)))
        if decision == 0:
            first_keys = keys
        change = 0.2 if keys[0] else (-1.0 if keys[1] else -0.2)
        for _ in range(UPDATES_PER_DECISION):
            travelled.append(distance)
            moving.append(speed)
            curves.append(curve[int((player_z + distance) // SEGMENT_LENGTH) % n])
            distance += speed * SEGMENT_LENGTH
            speed = min(1.0, max(0.0, speed + change * STEP))
            after.append(speed)
    return (np.array(travelled), np.array(moving), np.array(after), np.array(curves),
            first_keys)


def lateral_rollout(x, targets, moving, curves):
    """x after every update (targets, updates) when each decision steers (-1, 0, +1) to the x
    nearest its target at the decision's end; and each target's first steering."""
    step_x = 2 * moving * STEP                                   # per update, steering held
    drift = step_x * moving * curves * CENTRIFUGAL
    steer_sum = step_x.reshape(PLAN_DECISIONS, -1).cumsum(axis=1)
    drift_sum = drift.reshape(PLAN_DECISIONS, -1).cumsum(axis=1)
    xs = np.empty((len(targets), len(moving)))
    x = np.full(len(targets), float(x))
    choices = np.array([-1, 0, 1])
    for decision in range(PLAN_DECISIONS):
        ends = x[:, None] + choices * steer_sum[decision, -1] - drift_sum[decision, -1]
        steer = choices[np.argmin(np.abs(ends - targets[:, None]), axis=1)]
        if decision == 0:
            first_steer = steer
        span = slice(decision * UPDATES_PER_DECISION, (decision + 1) * UPDATES_PER_DECISION)
        xs[:, span] = x[:, None] + steer[:, None] * steer_sum[decision] - drift_sum[decision]
        x = xs[:, span.stop - 1]
    return xs, first_steer


def first_crash(xs, travelled, after, player_z, cars, x_bound):
    """The first update (targets,) at which each lateral rollout leaves |x| < x_bound - X_MARGIN
    or hits a car, len(travelled) when none: a car is hit as in physics.step (in the player's
    segment found before the move, slower than the player after it, centres closer than
    (PLAYER_W + width) * 0.4), with CAR_MARGIN more; cars = (z (C,), x after each update
    (U, C), speed (C,), width (C,)) as cars_near gives them, driving on at their speed."""
    updates = len(travelled)
    crash = np.where(np.abs(xs) >= x_bound - X_MARGIN, np.arange(updates), updates).min(axis=1)
    car_z, car_x, car_speed, car_width = cars
    if car_z.size:
        player_segment = (player_z + travelled) // SEGMENT_LENGTH                 # (U,)
        car_segment = (car_z + car_speed * SEGMENT_LENGTH * np.arange(1, updates + 1)[:, None]
                       ) // SEGMENT_LENGTH                                          # (U, C)
        meets = (car_segment == player_segment[:, None]) & (after[:, None] > car_speed)
        touch = (np.abs(xs[:, :, None] - car_x) < (PLAYER_W + car_width) * 0.4 + CAR_MARGIN)
        hit = (touch & meets).any(axis=2)                                         # (T, U)
        crash = np.minimum(crash, np.where(hit.any(axis=1), hit.argmax(axis=1), updates))
    return crash


def cars_near(track, traffic, player_z, player_x, player_speed, reach):
    """The cars within `reach` world units of the player's z, ahead or behind (a car behind that
    drives into the player's segment is hit if the player then drives faster): their z
    unwrapped to the player's, (C,); their x after each update of the plan, (U, C), from the
    game's steering AI (physics.update_cars) run on a copy of them and the cars up to
    AI_LOOKAHEAD segments further ahead, with the player driving straight on (the AI
    steers a car around the player only when the car is faster, and such a car is never hit);
    their speed as a fraction of max and width, (C,)."""
    updates = PLAN_DECISIONS * UPDATES_PER_DECISION
    if traffic is None or not traffic.z.size:
        return np.empty(0), np.empty((updates, 0)), np.empty(0), np.empty(0)
    length = track.length
    gap = (traffic.z - player_z + length / 2) % length - length / 2
    copied = np.abs(gap) <= reach + AI_LOOKAHEAD * SEGMENT_LENGTH
    near = (np.abs(gap) <= reach)[copied]
    cars = Traffic(z=traffic.z[copied], offset=traffic.offset[copied].copy(),
                   speed=traffic.speed[copied], kind=traffic.kind[copied])
    offsets = np.empty((updates, int(near.sum())))
    player_segment = player_z // SEGMENT_LENGTH
    for update in range(updates):
        segment = int(player_segment + update * player_speed) % track.n_segments
        update_cars(track, cars, segment, player_x, player_speed * MAX_SPEED, STEP)
        offsets[update] = cars.offset[near]
    return (player_z + gap[copied][near], offsets, cars.speed[near] / MAX_SPEED,
            cars.width[near])


def scripted9_plan(track, player_z, x, speed, traffic, x_bound):
    """Model-predictive driving: roll out every (speed cap, lateral target) plan for 3 s with
    the physics' equations and take the first decision of the cheapest: a plan that crashes
    costs more than any that does not (the later its crash the less), else SPEED_WEIGHT per unit
    of speed cap given up plus the distance of its target from the inside of the coming bend
    (half the 3-action driver's target). Returns (steer -1/0/+1, faster, slower)."""
    curve = track.curve
    segment = int(player_z // SEGMENT_LENGTH) % len(curve)
    preferred = 0.5 * scripted_target_x(curve, segment)
    cars = cars_near(track, traffic, player_z, x, speed,
                     PLAN_DECISIONS * SECONDS_PER_STEP * MAX_SPEED + SEGMENT_LENGTH)
    best = None
    for cap in SPEED_CAPS:
        travelled, moving, after, curves, keys = speed_profile(curve, player_z, speed, cap)
        xs, steer = lateral_rollout(x, LATERAL_TARGETS, moving, curves)
        crash = first_crash(xs, travelled, after, player_z, cars, x_bound)
        cost = np.where(crash < len(travelled), 1000.0 + len(travelled) - crash,
                        SPEED_WEIGHT * (1 - cap) + np.abs(LATERAL_TARGETS - preferred))
        k = int(np.argmin(cost))
        if best is None or cost[k] < best[0]:
            best = (cost[k], int(steer[k]), *keys)
    return best[1:]


def scripted9_action(env):
    """The action scripted9 takes in the env's state (action set "9")."""
    sim_env = env.unwrapped
    player, track = sim_env.player, sim_env.track
    steer, faster, slower = scripted9_plan(track, player.position + PLAYER_Z, player.x,
                                           player.speed / MAX_SPEED, sim_env.traffic,
                                           sim_env.x_bound)
    return sim_env.action_keys.index((steer < 0, steer > 0, faster, slower))


def scripted9_policy(state, env):
    return scripted9_action(env), None


START_CHECK_STEPS = 15  # 3 s of driving after each diverse start


def start_check(args, policy, starts):
    """Drive `starts` diverse starts for START_CHECK_STEPS steps each: a random segment, x drawn
    from U(-0.5, 0.5), a speed from U(0, 1) of max (from default_rng(args.seed)), then
    args.random_start_steps random actions; env seeds args.seed, args.seed + 1, ... Prints and
    returns how many crashed, how (car / sprite / off_road), and how many on the first step."""
    env = dqn_racer.make_env(args)
    rng = np.random.default_rng(args.seed)
    crashes, first_step = {}, 0
    for start in range(starts):
        options = {"start_position": "random", "start_x": float(rng.uniform(-0.5, 0.5)),
                   "start_speed": float(rng.uniform(0, 1)),
                   "random_start_steps": args.random_start_steps}
        env.reset(seed=args.seed + start, options=options)
        for step in range(START_CHECK_STEPS):
            _, _, terminated, truncated, info = env.step(policy(None, env)[0])
            if terminated:
                cause = info["collision"] or "off_road"
                crashes[cause] = crashes.get(cause, 0) + 1
                first_step += step == 0
            if terminated or truncated:
                break
    env.close()
    result = {"starts": starts, "crashes": sum(crashes.values()), "by_cause": crashes,
              "on_the_first_step": first_step}
    print("start check: {crashes}/{starts} diverse starts crashed within 3 s ({by_cause}), "
          "{on_the_first_step} on the first step".format(**result))
    return result


def drive_and_record(args, policy, label, path):
    """dqn_racer.drive_episodes with its env wrapped in a RecordEpisodes (its make_env is
    replaced while it drives), then the episodes saved to `path`; drive_episodes' results."""
    make_env, recorders = dqn_racer.make_env, []

    def make_recorded_env(*arguments, **options):
        recorders.append(RecordEpisodes(make_env(*arguments, **options)))
        return recorders[-1]

    dqn_racer.make_env = make_recorded_env
    try:
        results = dqn_racer.drive_episodes(args, policy, label)
    finally:
        dqn_racer.make_env = make_env
    (recorder,) = recorders
    episodes = recorder.episodes()
    save_episodes(path, episodes, recorder.settings)
    print(f"recorded {len(episodes)} episodes, {sum(e.steps for e in episodes)} steps, "
          f"{sum(len(e.lap_times()) for e in episodes)} laps to {path}")
    return results


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", choices=["random", "scripted", "scripted9"], required=True)
    parser.add_argument("--start-check", type=int, default=0, metavar="N",
                        help="instead of the evaluation: N diverse starts (random segment, x, "
                        "speed), 3 s each; count the crashes")
    parser.add_argument("--record", metavar="FILE.npz", default="",
                        help="save the episodes driven (frames, actions, rewards, settings) as "
                        "an episodes file, the format of sim.play --record")
    known, rest = parser.parse_known_args(argv)
    if known.record and known.start_check:
        parser.error("--record saves the evaluation's episodes; --start-check drives none")
    if known.record:
        try:
            check_destination(known.record)
        except ValueError as error:
            parser.error(str(error))
    trainer_parser = plumbing.build_parser(dqn_racer.Args)
    args = dqn_racer.Args(**vars(trainer_parser.parse_args(rest)))
    try:
        plumbing.validate(args)
    except ValueError as error:
        trainer_parser.error(str(error))
    if known.policy == "random":
        rng = np.random.default_rng(args.seed)

        def policy(state, env):
            return int(rng.integers(env.action_space.n)), None
    elif known.policy == "scripted":
        policy = scripted_policy
    else:
        if args.action_set != "9":
            trainer_parser.error("--policy scripted9 needs --action-set 9 (it brakes)")
        policy = scripted9_policy
    if known.start_check:
        return start_check(args, policy, known.start_check)
    if known.record:
        return drive_and_record(args, policy, f"baseline:{known.policy}", known.record)
    return dqn_racer.drive_episodes(args, policy, f"baseline:{known.policy}")


if __name__ == "__main__":
    main()
