"""The baselines of the results table, run through the trainer's own evaluation.

The scripted look-ahead driver proves that full laps of the paper's track are physically
reachable with 3 actions and a decision every 0.2 s — if it fails, the simulator or the
evaluation is broken, not the agent."""
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import baselines  # noqa: E402


def test_scripted_target_is_the_inside_of_the_coming_bend():
    curve = np.zeros(100)
    curve[10:40] = 4.0   # a right-hand (+4) bend starting 10 segments ahead of segment 0
    # from segment 0 the driver looks at segments 1..20, 11 of them in the bend
    assert baselines.scripted_target_x(curve, 0) == pytest.approx(0.2 * 4.0 * 11 / 20), (
        "the target is 0.2 x the mean curve of the next 20 segments")
    assert baselines.scripted_target_x(curve, 15) == pytest.approx(0.6), "clamped at 0.6"
    assert baselines.scripted_target_x(-curve, 15) == pytest.approx(-0.6), "left bends: x < 0"
    assert baselines.scripted_target_x(curve, 60) == 0.0, "centred on a straight"


def test_scripted_driver_completes_laps_and_random_does_not(capsys):
    common = ["--episodes", "2", "--seed", "3", "--eval-laps", "1"]
    scripted = baselines.main(["--policy", "scripted", *common])["total"]
    assert scripted["laps"] == 2 and scripted["crashes"] == 0, (
        "the look-ahead driver must complete a lap of v2 from both random starts")
    assert scripted["turns_completed"] == 2 * 20, "a lap of v2 has 20 curve sections"
    random = baselines.main(["--policy", "random", *common])["total"]
    assert random["crashes"] == 2 and random["laps"] == 0, "random driving crashes early"
