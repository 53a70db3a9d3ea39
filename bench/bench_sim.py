"""Agent steps per second of the racer envs, with Gymnasium's CarRacing-v3 as the peer.

Random actions through gymnasium.make, 84x84 RGB observations, action repeat 4 (one env step =
4 frames x 3 physics updates). CarRacing-v3 (discrete actions, its own 96x96 observation, one
frame per step) runs in the same process when box2d is installed. The machine is shared, so
quote the ratio rather than the absolute numbers. A second, shorter run per env splits the CPU
time of an agent step into physics (12 updates), render (one observation), reset (amortised
over the steps) and the rest (env bookkeeping, Gymnasium wrappers).

    python bench/bench_sim.py            # about 13 s per env (10 s + 3 s breakdown)
    python bench/bench_sim.py --quick    # about 3 s per env
    python bench/bench_sim.py --profile  # also print the top of a cProfile of RacerTraffic-v0
    python bench/bench_sim.py --parts    # also RacerTraffic-v0 without traffic / sprites / both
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


class PartTimer:
    """Wall time spent in a callable, accumulated while `enabled`."""

    def __init__(self, function):
        self.function, self.seconds, self.enabled = function, 0.0, True

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.function(*args, **kwargs)
        finally:
            if self.enabled:
                self.seconds += time.perf_counter() - start


def cost_breakdown(env, seconds, seed=0):
    """Microseconds per agent step in physics, render, reset (amortised) and the rest."""
    racer = env.unwrapped
    physics = racer._frame = PartTimer(racer._frame)  # instance attributes shadow the methods
    render = racer._observation = PartTimer(racer._observation)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    physics.seconds = render.seconds = reset_seconds = 0.0
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for action in rng.integers(0, env.action_space.n, 100):
            _, _, terminated, truncated, _ = env.step(int(action))
            if terminated or truncated:
                physics.enabled = render.enabled = False  # a reset's frames count as reset
                reset_start = time.perf_counter()
                env.reset()
                reset_seconds += time.perf_counter() - reset_start
                physics.enabled = render.enabled = True
        steps += 100
    total = time.perf_counter() - start
    parts = {"physics": physics.seconds, "render": render.seconds, "reset": reset_seconds}
    parts["other"] = total - sum(parts.values())
    del racer._frame, racer._observation
    return {name: value / steps * 1e6 for name, value in parts.items()}


def car_racing():
    try:
        return gym.make("CarRacing-v3", continuous=False)
    except gym.error.DependencyNotInstalled:
        return None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs (about 3 s per env)")
    parser.add_argument("--profile", action="store_true", help="cProfile RacerTraffic-v0")
    parser.add_argument("--parts", action="store_true", help="also RacerTraffic-v0 without its "
                        "traffic, without its roadside sprites and without both: what each costs")
    args = parser.parse_args()
    seconds = 2.0 if args.quick else 10.0

    results = {}
    for env_id in ("Racer-v0", "RacerTraffic-v0"):
        env = gym.make(env_id, obs_width=84, obs_height=84, obs_mode="rgb")
        results[env_id] = steps_per_second(env, seconds)
        parts = cost_breakdown(env, seconds / 3)
        print(f"{env_id:16s} {results[env_id]:8.0f} agent steps/s   us per step: "
              + "  ".join(f"{name} {value:.0f}" for name, value in parts.items()))
    peer = car_racing()
    if peer is None:
        print("CarRacing-v3: box2d not installed, no peer comparison")
    else:
        results["CarRacing-v3"] = steps_per_second(peer, seconds / 2)
        print(f"{'CarRacing-v3':16s} {results['CarRacing-v3']:8.0f} steps/s (discrete, random)")
        for env_id in ("Racer-v0", "RacerTraffic-v0"):
            print(f"{env_id} / CarRacing-v3 = {results[env_id] / results['CarRacing-v3']:.1f}x")

    if args.parts:
        full = results["RacerTraffic-v0"]
        for label, options in (("no traffic", {"traffic": 0}), ("no sprites", {"sprites": False}),
                               ("neither", {"traffic": 0, "sprites": False})):
            rate = steps_per_second(gym.make("RacerTraffic-v0", **options), seconds)
            print(f"RacerTraffic-v0, {label:10s} {rate:8.0f} agent steps/s: what it leaves out "
                  f"costs {1e6 / full - 1e6 / rate:.0f} us per step")

    if args.profile:
        env = gym.make("RacerTraffic-v0")
        profile = cProfile.Profile()
        profile.runcall(steps_per_second, env, seconds)
        pstats.Stats(profile).sort_stats("tottime").print_stats(15)


if __name__ == "__main__":
    main()
