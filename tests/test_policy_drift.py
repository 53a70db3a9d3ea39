"""experiments/policy_drift.py: action gaps and agreement by known answers, and a run on two
checkpoints trained here: a checkpoint agrees with itself everywhere, the rows are in order."""
import json
import pathlib
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import policy_drift  # noqa: E402


def test_action_gaps_known_values():
    q = [[1.0, 3.0, 2.5], [5.0, 5.0, 0.0], [-1.0, -4.0, -2.0]]
    assert policy_drift.action_gaps(q).tolist() == [0.5, 0.0, 1.0], (
        "best minus second best; a tie has gap 0; negative values too")
    with pytest.raises(ValueError, match="actions >= 2"):
        policy_drift.action_gaps([[1.0], [2.0]])


def test_agreement_counts_equal_greedy_actions():
    a = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0]], dtype=float)
    b = np.array([[2, 0, 0], [0, 0, 1], [0, 0, 5], [0, 3, 0]], dtype=float)
    assert policy_drift.agreement(a, b) == 0.5 and policy_drift.agreement(a, a) == 1.0
    with pytest.raises(ValueError, match="one shape"):
        policy_drift.agreement(a, b[:2])


def test_drift_rows_compare_with_the_first_and_the_previous():
    ref = np.array([[2.0, 1.0], [1.0, 2.0]])
    flip_one = np.array([[2.0, 1.0], [3.0, 2.0]])
    flip_both = np.array([[1.0, 2.0], [3.0, 2.0]])
    rows = policy_drift.drift_rows(["r", "a", "b"], [ref, flip_one, flip_both])
    assert [row["agrees_with_reference"] for row in rows] == [1.0, 0.5, 0.0]
    assert [row["agrees_with_previous"] for row in rows] == [None, 0.5, 0.5]
    assert rows[0]["median_max_q"] == 2.0 and rows[0]["median_action_gap"] == 1.0
    assert rows[0]["small_gap_share"] == 0.0


def test_drift_of_two_tiny_checkpoints(tmp_path, capsys):
    policy_drift.dqn_racer.main([
        "--total-steps", "200", "--learning-starts", "100", "--replay-size", "400",
        "--obs-size", "36", "--track", "easy", "--runs-dir", str(tmp_path), "--run-name", "t",
        "--checkpoint-every", "100", "--threads", "1"])
    first, last = str(tmp_path / "t" / "step_100.pt"), str(tmp_path / "t" / "step_200.pt")
    out = tmp_path / "drift.json"
    result = policy_drift.main([first, last, first, "--episodes", "2", "--track", "easy",
                                "--max-episode-steps", "30", "--threads", "1",
                                "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["states"] == sum(result["reference_episode_steps"]) > 0, (
        "one state per step the reference drove")
    rows = result["rows"]
    assert [row["checkpoint"] for row in rows] == [first, last, first]
    assert rows[0]["agrees_with_reference"] == rows[2]["agrees_with_reference"] == 1.0
    assert rows[2]["agrees_with_previous"] == rows[1]["agrees_with_reference"]
    assert "same action as the reference" in capsys.readouterr().out


def test_bad_options_name_the_problem(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit:
        policy_drift.main([str(tmp_path / "only.pt")])
    assert exit.value.code == 2 and "at least two checkpoints" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        policy_drift.main([str(tmp_path / "a.pt"), str(tmp_path / "b.pt")])
    assert "does not exist" in capsys.readouterr().err
