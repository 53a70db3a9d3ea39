"""experiments/compare_human.py: a person's recorded laps against an evaluation's laps."""
import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import compare_human  # noqa: E402
import sim  # noqa: E402
from sim.recording import TELEMETRY, Episode, env_settings, save_episodes  # noqa: E402


def save_laps(path, *episodes):
    """An episodes file of tiny episodes, one per (lap, last_lap_time) pair of per-frame lists."""
    recorded = []
    for lap, last_lap_time in episodes:
        steps = len(lap) - 1
        telemetry = {name: np.zeros(steps + 1, kind) for name, kind in TELEMETRY.items()}
        telemetry.update(lap=np.array(lap), last_lap_time=np.array(last_lap_time))
        recorded.append(Episode(
            frames=np.zeros((steps + 1, 2, 2, 3), np.uint8), actions=np.full(steps, 6),
            rewards=np.zeros(steps), terminated=np.zeros(steps, bool),
            truncated=np.zeros(steps, bool), telemetry=telemetry,
            reset={"seed": 0, "options": {}, "rng_state": None}))
    save_episodes(path, recorded, env_settings(sim.RacerEnv(action_set="9")))


def test_best_laps_compared(tmp_path, capsys):
    recording = tmp_path / "me.npz"
    # a first lap of 85 s then one of 81.25 s; a second episode without a lap
    save_laps(recording, ([0, 0, 1, 1, 2], [0, 0, 85.0, 85.0, 81.25]), ([0, 0], [0, 0]))
    evaluation = tmp_path / "eval.json"
    evaluation.write_text(json.dumps({"episodes": [{"lap_times": [79.0, 78.5]},
                                                   {"lap_times": []}], "total": {}}))
    lines = compare_human.main([str(recording), "--eval-json", str(evaluation)])
    assert lines == ["you: 2 laps, best 1.21.2, mean 1.23.1",
                     "the agent: 2 laps, best 1.18.5, mean 1.18.7",
                     "your best lap is 2.8 s slower than the agent's"]
    assert capsys.readouterr().out.splitlines() == lines


def test_no_laps_and_faster():
    assert compare_human.comparison([], [70.0]) == ["you: no lap completed",
                                                    "the agent: 1 lap, best 1.10.0, mean 1.10.0"]
    assert compare_human.comparison([69.0], [70.0])[-1] == \
        "your best lap is 1.0 s faster than the agent's"


def test_an_evaluation_without_lap_times_is_refused_by_name(tmp_path, capsys):
    recording = tmp_path / "me.npz"
    save_laps(recording, ([0, 1], [0, 85.0]))
    evaluation = tmp_path / "old.json"
    evaluation.write_text(json.dumps({"episodes": [{"turns_completed": 3}], "total": {}}))
    with pytest.raises(SystemExit):
        compare_human.main([str(recording), "--eval-json", str(evaluation)])
    assert 'episode 0 of the evaluation JSON has no "lap_times"' in capsys.readouterr().err


def test_a_recording_that_is_not_an_episodes_file_is_refused_by_name(tmp_path, capsys):
    old = tmp_path / "old.npz"  # what sim.play --record wrote before the episodes file
    np.savez(old, lap_times=np.array([85.0]))
    evaluation = tmp_path / "eval.json"
    evaluation.write_text(json.dumps({"episodes": [], "total": {}}))
    with pytest.raises(SystemExit) as exit:
        compare_human.main([str(old), "--eval-json", str(evaluation)])
    assert exit.value.code == 2
    assert f"{old} is not an episodes file" in capsys.readouterr().err
