"""Playing by keyboard: sim.play through gymnasium.utils.play, render_mode="human" and the key
table, headless with SDL's dummy video driver.

The scripted sessions run in a subprocess: importing gymnasium.utils.play switches matplotlib to
TkAgg, which would break the plotting tests run later in this process.
"""
import json
import os
import pathlib
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import sim  # noqa: F401
from sim.play import _option_value, build_parser, main, make_play_env
from sim.recording import load_episodes, replay
from sim.window import lap_caption

pygame = pytest.importorskip("pygame")

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOOP, FASTER, RIGHT_FASTER, SLOWER = 8, 6, 3, 7  # the "9" set's indices

# `python -m sim.play ... --record` with a script that posts key events to pygame's queue after
# the given step (1-based); gymnasium's play loop reads the queue after each step, so each post
# changes the action of the next step. "interrupt" sends this process SIGINT, as Ctrl-C does.
DRIVER = """
import json, os, signal, sys
os.environ["SDL_VIDEODRIVER"] = "dummy"
import pygame
import sim.play

KEY = {"up": pygame.K_UP, "down": pygame.K_DOWN, "right": pygame.K_RIGHT}
SCRIPT = {1: [("down", "up")], 16: [("down", "right")],
          18: [("up", "right"), ("up", "up"), ("down", "down")], 21: [(sys.argv[2], None)]}
steps = 0

def script(*transition):
    global steps
    steps += 1
    for kind, key in SCRIPT.get(steps, []):
        if kind == "quit":
            pygame.event.post(pygame.event.Event(pygame.QUIT))
        elif kind == "interrupt":
            os.kill(os.getpid(), signal.SIGINT)
        else:
            event = pygame.KEYDOWN if kind == "down" else pygame.KEYUP
            pygame.event.post(pygame.event.Event(event, key=KEY[key]))

code = sim.play.main(["Racer-v0", "--track", "straight", "--render-width", "160",
                      "--render-height", "120", "--fps", "1000", "--seed", "0", "--record",
                      sys.argv[1]], keys=lambda env: script)
print(json.dumps({"display_open": pygame.display.get_init(), "steps": steps}))
sys.exit(code)
"""


def run_driver(path, last):
    """The DRIVER script's session, ended at step 21 by `last` ("quit" or "interrupt")."""
    return subprocess.run([sys.executable, "-c", DRIVER, str(path), last], cwd=ROOT,
                          timeout=120, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_scripted_keys_drive_the_car_and_quit_closes_the_window(tmp_path):
    path = tmp_path / "session.npz"
    done = run_driver(path, "quit")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1]) == {"display_open": False, "steps": 21}
    (episode,), settings = load_episodes(path)
    actions = episode.actions.tolist()
    assert actions == [NOOP] + [FASTER] * 15 + [RIGHT_FASTER] * 2 + [SLOWER] * 3
    assert not episode.terminated.any() and not episode.truncated.any()
    x, speed = episode.telemetry["x"][1:], episode.telemetry["speed"][1:]  # after each step
    assert np.all(x[:16] == 0)                  # the straight track, no steering: centred
    assert np.all(np.diff(x[15:18]) > 0)        # right held: x grows every step
    assert np.all(np.diff(speed[:18]) > 0)      # up held: faster every step
    assert np.all(np.diff(speed[17:]) < 0)      # down held: the brake lowers the speed
    assert episode.frames.shape == (22, 84, 84, 3), "the reset's frame and one per step"
    assert episode.lap_times() == [] and episode.reset == {"seed": 0, "options": {},
                                                           "rng_state": None}
    assert (settings["track"], settings["action_set"], settings["obs_width"]) == (
        "straight", "9", 84)
    again = replay(settings, episode)
    np.testing.assert_array_equal(again.frames, episode.frames,
                                  err_msg="the recording replays to its frames from its seed")
    assert "21 steps, 0 episodes ended; laps: none" in done.stdout


def test_ctrl_c_saves_the_recording_and_exits_130_without_a_traceback(tmp_path):
    path = tmp_path / "session.npz"
    done = run_driver(path, "interrupt")
    assert done.returncode == 130, done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    assert "stopped by Ctrl-C: 21 steps, 0 episodes ended; laps: none" in done.stdout
    assert json.loads(done.stdout.splitlines()[-1]) == {"display_open": False, "steps": 21}
    (episode,), _ = load_episodes(path)
    assert episode.steps == 21 and len(episode.frames) == 22, "every step driven is saved"


def test_a_recording_that_cannot_be_written_is_refused_before_playing(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit:
        main(["Racer-v0", "--record", str(tmp_path / "no" / "me.npz")])
    assert exit.value.code == 2
    assert f"cannot record to {tmp_path / 'no' / 'me.npz'}: no folder" in capsys.readouterr().err


def test_without_pygame_play_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pygame", None)  # `import pygame` raises ImportError
    assert main(["Racer-v0"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        'racer-play: playing or render_mode="human" needs pygame: pip install "dqn-racer[play]"']


def test_record_with_keys_records_the_scripted_drivers_lap_through_play(tmp_path, monkeypatch):
    """experiments/record_with_keys.py: a lap of the 375-segment easy track, its keys pressed
    after each step from scripted9's decision; the first step has no key yet (noop)."""
    path = tmp_path / "keys.npz"
    done = subprocess.run([sys.executable, "experiments/record_with_keys.py", "--track", "easy",
                           "--laps", "1", "--obs-width", "36", "--obs-height", "36", "--seed",
                           "0", "--record", str(path)], cwd=ROOT, timeout=120,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    (episode,), settings = load_episodes(path)
    assert len(episode.lap_times()) == 1 and episode.telemetry["lap"][-1] == 1
    assert f"{episode.steps} steps, 0 episodes ended" in done.stdout
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import baselines
    env = sim.RacerEnv(**settings)
    env.reset(seed=0)
    chosen = [NOOP]
    for action in episode.actions[:-1]:
        env.step(int(action))
        chosen.append(baselines.scripted9_action(env))
    assert episode.actions.tolist() == chosen, "the keys held are scripted9's choice"
    assert len(set(chosen)) > 2, "it steers, not only faster"


def test_keys_to_action_is_the_nine_action_table():
    env = make_play_env("Racer-v0")
    keys = env.unwrapped.get_keys_to_action()
    left, right, up, down = pygame.K_LEFT, pygame.K_RIGHT, pygame.K_UP, pygame.K_DOWN
    expected = {(left, up): 0, (left, down): 1, (left,): 2, (right, up): 3, (right, down): 4,
                (right,): 5, (up,): 6, (down,): 7}
    assert keys == {tuple(sorted(combination)): action for combination, action in
                    expected.items()}
    assert env.unwrapped.action_names[8] == "noop"  # no key: play's noop


def test_human_render_mode_shows_the_rgb_view_with_the_lap_caption(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    size = {"render_width": 160, "render_height": 120}
    human = gym.make("Racer-v0", render_mode="human", **size)
    shown = gym.make("Racer-v0", render_mode="rgb_array", **size)
    human.reset(seed=0)
    shown.reset(seed=0)
    for _ in range(2):
        human.step(FASTER - 4)  # faster in the default "3" set
        _, _, _, _, info = shown.step(FASTER - 4)
    assert human.render() is None
    surface = pygame.display.get_surface()
    assert surface.get_size() == (160, 120)
    np.testing.assert_array_equal(pygame.surfarray.array3d(surface).swapaxes(0, 1),
                                  shown.render())
    assert pygame.display.get_caption()[0] == lap_caption(info)
    human.close()
    assert not pygame.display.get_init()


def test_lap_caption():
    info = {"lap": 0, "lap_time": 12.34, "last_lap_time": 0.0}
    assert lap_caption(info) == "DQN Racer   lap 1   time 12.3"
    info = {"lap": 2, "lap_time": 3.0, "last_lap_time": 75.36}
    assert lap_caption(info, 70.0) == \
        "DQN Racer   lap 3   time 3.0   last lap 1.15.3   best lap 1.10.0"


def test_flags_are_the_env_arguments():
    args = vars(build_parser().parse_args(
        ["RacerTraffic-v0", "--track-seed", "3", "--sprites", "false", "--start-position",
         "random", "--x-bound", "1.0", "--max-laps", "none"]))
    assert args == {"env_id": "RacerTraffic-v0", "fps": None, "zoom": None, "seed": None,
                    "record": None, "track_seed": 3, "sprites": False,
                    "start_position": "random", "x_bound": 1.0, "max_laps": None}
    assert [_option_value(t) for t in ("7", "0.5", "v4", "True")] == [7, 0.5, "v4", True]


@pytest.mark.parametrize("env_id, options, message", [
    ("CartPole-v1", {}, "not a racer environment"),
    ("Racer-v0", {"action_set": "3"}, "action_set"),
])
def test_make_play_env_refuses_what_play_cannot_drive(env_id, options, message):
    with pytest.raises(ValueError, match=message):
        make_play_env(env_id, **options)


def test_main_refuses_an_id_that_is_not_a_racer(capsys):
    with pytest.raises(SystemExit):
        main(["CartPole-v1"])
    assert "not a racer environment" in capsys.readouterr().err
