"""Agent steps per second of the racer envs, with Gymnasium's CarRacing-v3 as the peer.

Random actions through gymnasium.make, 84x84 RGB observations, action repeat 4 (one env step =
4 frames x 3 physics updates). CarRacing-v3 (discrete actions, its own 96x96 observation, one
frame per step) runs in the same process when box2d is installed. The machine is shared, so
quote the ratio rather than the absolute numbers.

    python bench/bench_sim.py            # about 10 s per env
    python bench/bench_sim.py --quick    # about 2 s per env
    python bench/bench_sim.py --profile  # also print the top of a cProfile of RacerTraffic-v0
"""
import argparse
import cProfile
import pathlib
import pstats
import sys
import time

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run from a checkout
import sim  # noqa: E402,F401  (registers the envs)


def steps_per_second(env, seconds, seed=0):
    """Random-action agent steps per second over about `seconds` of wall time."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for action in rng.integers(0, env.action_space.n, 100):
            _, _, terminated, truncated, _ = env.step(int(action))
            if terminated or truncated:
                env.reset()
        steps += 100
    return steps / (time.perf_counter() - start)


def car_racing():
    try:
        return gym.make("CarRacing-v3", continuous=False)
    except gym.error.DependencyNotInstalled:
        return None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs (about 2 s per env)")
    parser.add_argument("--profile", action="store_true", help="cProfile RacerTraffic-v0")
    args = parser.parse_args()
    seconds = 2.0 if args.quick else 10.0

    results = {}
    for env_id in ("Racer-v0", "RacerTraffic-v0"):
        env = gym.make(env_id, obs_width=84, obs_height=84, obs_mode="rgb")
        results[env_id] = steps_per_second(env, seconds)
        print(f"{env_id:16s} {results[env_id]:8.0f} agent steps/s")
    peer = car_racing()
    if peer is None:
        print("CarRacing-v3: box2d not installed, no peer comparison")
    else:
        results["CarRacing-v3"] = steps_per_second(peer, seconds / 2)
        print(f"{'CarRacing-v3':16s} {results['CarRacing-v3']:8.0f} steps/s (discrete, random)")
        for env_id in ("Racer-v0", "RacerTraffic-v0"):
            print(f"{env_id} / CarRacing-v3 = {results[env_id] / results['CarRacing-v3']:.1f}x")

    if args.profile:
        env = gym.make("RacerTraffic-v0")
        profile = cProfile.Profile()
        profile.runcall(steps_per_second, env, seconds)
        pstats.Stats(profile).sort_stats("tottime").print_stats(15)


if __name__ == "__main__":
    main()
