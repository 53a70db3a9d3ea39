"""sim.recording: the episodes file of sim.play --record and experiments/baselines.py --record.

Small envs (16 x 12 frames) drive a few dozen steps; every check is exact."""
import json
import os
import zipfile

import gymnasium as gym
import numpy as np
import pytest

import sim  # noqa: F401  (registers the ids)
from sim import recording
from sim.recording import (MATCHED_SETTINGS, STEP_ARRAYS, TELEMETRY, RecordEpisodes,
                           RecordingError, check_settings, env_settings, lap_times,
                           load_demonstrations, load_episodes, replay, save_episodes)

SMALL = {"obs_width": 16, "obs_height": 12, "action_set": "9"}
FASTER = 6  # in the "9" set


def record_session(**options):
    """Two episodes on the hilly track with cars and sprites: a seeded diverse start with
    random actions in the reset, then a reset without a seed; a recorder and its episodes."""
    env = RecordEpisodes(gym.make("Racer-v0", track="v4", traffic=30, sprites=True,
                                  **{**SMALL, **options}))
    rng = np.random.default_rng(0)
    env.reset(seed=7, options={"start_position": "random", "start_x": 0.25,
                               "start_speed": np.float64(0.4), "random_start_steps": 3})
    for _ in range(12):
        env.step(int(rng.integers(9)))
    env.reset()
    for _ in range(9):
        env.step(FASTER)
    env.close()
    return env, env.episodes()


@pytest.fixture(scope="module")
def session():
    return record_session()


@pytest.fixture
def saved(tmp_path, session):
    env, episodes = session
    path = tmp_path / "me.npz"
    save_episodes(path, episodes, env.settings)
    return path


def assert_same_episode(got, expected, what):
    for name in ("frames", *STEP_ARRAYS):
        a, b = getattr(got, name), getattr(expected, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), f"{what}: {name} differ"
    for name in TELEMETRY:
        assert np.array_equal(got.telemetry[name], expected.telemetry[name]), (
            f"{what}: telemetry {name} differs")
    assert got.reset == expected.reset, f"{what}: reset {got.reset} != {expected.reset}"


def test_the_recorder_keeps_the_reset_frame_and_every_step(session):
    env, episodes = session
    assert [episode.steps for episode in episodes] == [12, 9]
    assert [episode.frames.shape for episode in episodes] == [(13, 12, 16, 3), (10, 12, 16, 3)]
    first, second = episodes
    assert first.reset["seed"] == 7 and first.reset["rng_state"] is None
    assert first.reset["options"] == {"start_position": "random", "start_x": 0.25,
                                      "start_speed": 0.4, "random_start_steps": 3}
    assert second.reset["seed"] is None and second.reset["rng_state"]["bit_generator"] == "PCG64"
    assert second.actions.tolist() == [FASTER] * 9
    assert np.all(np.diff(second.telemetry["speed"]) > 0), "faster held: faster every step"


def test_a_round_trip_keeps_every_array_exactly(saved, session):
    env, episodes = session
    loaded, settings = load_episodes(saved)
    assert settings == env.settings
    assert len(loaded) == len(episodes)
    for number, (got, expected) in enumerate(zip(loaded, episodes)):
        assert_same_episode(got, expected, f"episode {number} after save and load")


def test_episodes_replay_to_the_same_frames(saved):
    """The env is deterministic for a seed and actions: each episode, the second one after a
    reset without a seed (from the recorded generator state) included, is driven again."""
    episodes, settings = load_episodes(saved)
    for number, episode in enumerate(episodes):
        assert_same_episode(replay(settings, episode), episode, f"episode {number} replayed")


def test_the_settings_of_an_env():
    traffic = env_settings(gym.make("RacerTraffic-v0"))
    assert traffic == {
        "obs_mode": "rgb", "obs_width": 84, "obs_height": 84, "action_set": "3",
        "track": "v4", "track_seed": None, "traffic": 200, "sprites": True, "reward": "R2",
        "reward_reduce": "mean", "x_bound": 0.8, "max_steps": None, "max_laps": None,
        "random_start_steps": 0, "start_position": 0.0, "start_x": 0.0, "start_speed": 0.0}
    random = env_settings(sim.RacerEnv(track="random", track_seed=3, reward="raphie",
                                       obs_mode="gray", start_position="random"))
    assert (random["track"], random["track_seed"], random["reward"], random["obs_mode"],
            random["start_position"]) == ("random", 3, "R2", "gray", "random"), (
        "the random layout's seed; an alias's reward by its name")
    assert env_settings(sim.RacerEnv(track="random"))["track_seed"] == 0, "None builds seed 0"
    with pytest.raises(ValueError, match="custom reward_fn cannot be recorded"):
        env_settings(sim.RacerEnv(reward_fn=lambda telemetry: 0.0))


@pytest.mark.parametrize("name", MATCHED_SETTINGS)
def test_each_differing_setting_is_named(name, session):
    recorded = session[0].settings
    other = {"obs_mode": "gray", "obs_width": 84, "obs_height": 84, "action_set": "3",
             "track": "v2", "track_seed": 5, "traffic": 0, "sprites": False,
             "reward": "R1", "reward_reduce": "sum", "x_bound": 1.0}[name]
    assert recorded[name] != other
    with pytest.raises(RecordingError) as refused:
        check_settings(recorded, {**recorded, name: other}, "me.npz")
    assert str(refused.value) == (f"me.npz was recorded with {MATCHED_SETTINGS[name]} "
                                  f"{recorded[name]}, the run uses {other}")


def test_demonstrations_of_other_settings_are_refused_in_one_line(saved):
    wanted = env_settings(gym.make("Racer-v0", track="v4", traffic=30, sprites=True,
                                   **{**SMALL, "action_set": "3"}))
    with pytest.raises(RecordingError) as refused:
        load_demonstrations(saved, wanted)
    assert str(refused.value) == f"{saved} was recorded with action set 9, the run uses 3"
    same = env_settings(gym.make("Racer-v0", track="v4", traffic=30, sprites=True, max_laps=1,
                                 start_position="random", **SMALL))
    assert len(load_demonstrations(saved, same)) == 2, (
        "where episodes start and end (max_laps, start_position) is not matched")


def test_the_first_difference_is_named_first(session):
    recorded = session[0].settings
    wanted = {**recorded, "obs_width": 84, "traffic": 0}
    with pytest.raises(RecordingError, match="observation width 16, the run uses 84$"):
        check_settings(recorded, wanted, "me.npz")


def flip_byte_in(path, member):
    """Flip one byte in the middle of the stored data of archive member `member`."""
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(member)
    with open(path, "r+b") as file:
        file.seek(info.header_offset + 26)
        name_length, extra_length = np.frombuffer(file.read(4), dtype="<u2")
        middle = info.header_offset + 30 + name_length + extra_length + info.compress_size // 2
        file.seek(middle)
        byte = file.read(1)[0]
        file.seek(middle)
        file.write(bytes([byte ^ 0x01]))


@pytest.mark.parametrize("member", ["frames.npy", "actions.npy", "settings.npy"])
def test_a_flipped_byte_is_refused_by_name(saved, member):
    flip_byte_in(saved, member)
    with pytest.raises(RecordingError, match=f"^{saved} is damaged or truncated"):
        load_episodes(saved)


@pytest.mark.parametrize("keep", [0.0, 0.5, 0.99])
def test_a_truncated_file_is_refused_by_name(saved, keep):
    data = saved.read_bytes()
    saved.write_bytes(data[:int(len(data) * keep)])
    with pytest.raises(RecordingError, match=f"^{saved} is not an episodes file"):
        load_episodes(saved)


def rewrite(path, change):
    """The archive at `path` written again (without the checksum's update) after change(arrays)."""
    with np.load(path) as archive:
        arrays = dict(archive)
    change(arrays)
    np.savez_compressed(path, **arrays)


def test_changed_content_fails_the_checksum(saved):
    def other_first_action(arrays):
        arrays["actions"][0] = (arrays["actions"][0] + 1) % 9

    rewrite(saved, other_first_action)
    with pytest.raises(RecordingError, match=f"^{saved} is damaged: its checksum does not match"):
        load_episodes(saved)


def test_a_missing_key_is_refused_by_name(saved):
    rewrite(saved, lambda arrays: arrays.pop("rewards"))
    with pytest.raises(RecordingError) as refused:
        load_episodes(saved)
    assert str(refused.value) == f"{saved} is damaged: it has no rewards"


def test_a_pickle_inside_is_refused(saved):
    def pickled_resets(arrays):
        arrays["resets"] = np.array([{"seed": 7}, {"seed": None}], dtype=object)

    rewrite(saved, pickled_resets)
    with pytest.raises(RecordingError) as refused:
        load_episodes(saved)
    assert str(refused.value) == (f"{saved} is refused: it holds a pickled object, which an "
                                  f"episodes file never does")


def test_other_files_are_refused_by_name(tmp_path):
    old = tmp_path / "old.npz"  # what sim.play --record wrote before this format
    np.savez(old, frames=np.zeros((1, 2, 2, 3), np.uint8), lap_times=np.array([80.0]))
    with pytest.raises(RecordingError, match=f"^{old} is not an episodes file .*record it again"):
        load_episodes(old)
    newer = tmp_path / "newer.npz"
    np.savez(newer, format=np.array(recording.FORMAT), version=np.array(2))
    with pytest.raises(RecordingError, match=f"^{newer} is episodes format version 2; this code "
                                             f"reads version 1$"):
        load_episodes(newer)
    with pytest.raises(RecordingError, match=f"^{tmp_path / 'none.npz'} does not exist$"):
        load_episodes(tmp_path / "none.npz")
    with pytest.raises(RecordingError, match=f"^{tmp_path} is not a file$"):
        load_episodes(tmp_path)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(saved, session, monkeypatch):
    before = saved.read_bytes()

    def fail(file, **arrays):
        file.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", fail)
    with pytest.raises(OSError, match="disk full"):
        save_episodes(saved, session[1], session[0].settings)
    assert saved.read_bytes() == before
    assert os.listdir(saved.parent) == [saved.name]


def test_an_episode_without_its_reset_frame_is_not_saved(tmp_path, session):
    env, (episode, _) = session
    cut = recording.Episode(**{**vars(episode), "frames": episode.frames[1:]})
    with pytest.raises(ValueError, match="episode 0 has 12 frames of uint8 for 12 steps"):
        save_episodes(tmp_path / "cut.npz", [cut], env.settings)


def test_lap_times_are_the_last_lap_time_where_the_lap_counter_rises():
    lap = [0, 0, 1, 1, 2, 2]
    last_lap_time = [0.0, 0.0, 80.0, 80.0, 78.5, 78.5]
    assert lap_times(lap, last_lap_time) == [80.0, 78.5]
    assert lap_times([0], [0.0]) == []


def test_laps_driven_are_counted_alike_while_recording_and_from_the_file(tmp_path):
    """Two laps of the 500-segment straight at full throttle (max_laps=2 truncates), then a
    second episode: the recorder's running lap_times equal the saved episodes' lap times."""
    env = RecordEpisodes(gym.make("Racer-v0", track="straight", max_laps=2, **SMALL))
    for seed in (0, 1):
        env.reset(seed=seed)
        truncated = False
        while not truncated:
            _, _, terminated, truncated, _ = env.step(FASTER)
            assert not terminated
    save_episodes(tmp_path / "laps.npz", env.episodes(), env.settings)
    episodes, settings = load_episodes(tmp_path / "laps.npz")
    assert settings["max_laps"] == 2
    laps = [episode.lap_times() for episode in episodes]
    assert [len(times) for times in laps] == [2, 2] and laps[0] == laps[1]
    assert laps[0][1] < laps[0][0], "the second lap starts at speed: faster"
    assert env.lap_times == laps[0] + laps[1]
    assert [bool(episode.truncated[-1]) for episode in episodes] == [True, True]


def test_the_file_is_plain_arrays_and_json(saved):
    with np.load(saved, allow_pickle=False) as archive:
        assert str(archive["format"]) == "dqn-racer episodes" and int(archive["version"]) == 1
        assert json.loads(str(archive["settings"]))["action_set"] == "9"
        assert archive["steps"].tolist() == [12, 9] and len(archive["frames"]) == 12 + 9 + 2
