"""gymnasium.make_vec on the racer: every info value keeps one type, so sync and async vector
envs can stack it, the same seed gives the same observations, and each env ends at the registered
time limit."""
import hashlib

import gymnasium as gym
import numpy as np
import pytest

import sim  # registers the ids

NUM_ENVS, STEPS = 4, 500


def rollout(mode, seed=0):
    """(hash of every observation, reward and termination, the last info, resets seen) of STEPS
    random steps; the actions come from their own seeded generator."""
    envs = gym.make_vec("Racer-v0", num_envs=NUM_ENVS, vectorization_mode=mode)
    rng = np.random.default_rng(seed)
    digest = hashlib.sha256()
    obs, info = envs.reset(seed=seed)
    digest.update(obs.tobytes())
    ended = 0
    for _ in range(STEPS):
        obs, reward, terminated, truncated, info = envs.step(
            rng.integers(0, envs.single_action_space.n, NUM_ENVS))
        digest.update(obs.tobytes())
        digest.update(reward.tobytes())
        digest.update(terminated.tobytes())
        ended += int(terminated.sum())
        assert info["lane"].dtype.kind == "i" and info["last_lap_time"].dtype == np.float64
    envs.close()
    return digest.hexdigest(), info, ended


def test_sync_vector_env_is_seeded_and_stacks_info():
    first, info, ended = rollout("sync")
    assert ended > 0, "random driving leaves the road: the off-road info must stack too"
    assert rollout("sync")[0] == first
    assert rollout("sync", seed=1)[0] != first
    assert set(info["collision"]) <= {"", "car", "sprite"}


def test_async_vector_env_matches_sync():
    assert rollout("async")[0] == rollout("sync")[0]


def test_info_values_keep_their_type_across_steps_and_ends():
    env = gym.make("RacerTraffic-v0")
    rng = np.random.default_rng(3)
    _, first = env.reset(seed=3)
    types = {key: type(value) for key, value in first.items()}
    seen_lanes, seen_collisions = set(), set()
    for _ in range(600):
        _, _, terminated, truncated, info = env.step(int(rng.integers(3)))
        assert {key: type(value) for key, value in info.items()} == types
        seen_lanes.add(info["lane"])
        seen_collisions.add(info["collision"])
        if terminated and info["off_road"]:  # the trainer's crash label: collision or off_road
            assert info["collision"] == "" and info["lane"] == -1
        if terminated or truncated:
            env.reset()
    assert seen_lanes == {-1, 0, 1, 2} and seen_collisions == {"", "car"}
    assert types["lane"] is int and types["collision"] is str and types["x"] is float



def test_every_env_of_a_vector_env_ends_at_the_registered_time_limit():
    envs = gym.make_vec("Racer-v0", num_envs=2, vectorization_mode="sync", track="straight",
                        obs_width=36, obs_height=36)
    envs.reset(seed=0)
    straight_on = np.full(2, 2)  # "faster": on the straight track it never leaves the road
    for step in range(1, sim.MAX_EPISODE_STEPS + 1):
        _, _, terminated, truncated, _ = envs.step(straight_on)
        assert not terminated.any()
        assert truncated.all() == (step == sim.MAX_EPISODE_STEPS), f"step {step}: {truncated}"
    envs.close()
