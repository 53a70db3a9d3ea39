"""experiments/compare_human.py: a person's recorded laps against an evaluation's laps."""
import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import compare_human  # noqa: E402


def test_best_laps_compared(tmp_path, capsys):
    recording = tmp_path / "me.npz"
    np.savez(recording, lap_times=np.array([85.0, 81.25]))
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
    np.savez(recording, lap_times=np.array([85.0]))
    evaluation = tmp_path / "old.json"
    evaluation.write_text(json.dumps({"episodes": [{"turns_completed": 3}], "total": {}}))
    with pytest.raises(SystemExit):
        compare_human.main([str(recording), "--eval-json", str(evaluation)])
    assert 'episode 0 of the evaluation JSON has no "lap_times"' in capsys.readouterr().err
