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
"""
import argparse
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import dqn_racer  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402
from sim.track import PLAYER_Z, SEGMENT_LENGTH  # noqa: E402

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


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", choices=["random", "scripted"], required=True)
    known, rest = parser.parse_known_args(argv)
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
    else:
        policy = scripted_policy
    return dqn_racer.drive_episodes(args, policy, f"baseline:{known.policy}")


if __name__ == "__main__":
    main()
