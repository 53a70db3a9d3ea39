"""experiments/eval_checkpoints.py: one greedy evaluation per step_<N>.pt, the same as --eval."""
import csv
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import eval_checkpoints  # noqa: E402

dqn_racer = eval_checkpoints.dqn_racer  # the script it evaluates with (not --impl)

SMALL = ["--track", "easy", "--obs-size", "36", "--replay-size", "500", "--learning-starts", "100",
         "--eps-decay-steps", "200", "--target-period", "10", "--max-episode-steps", "60",
         "--threads", "1"]
EVAL = ["--episodes", "2", "--eval-laps", "1", "--seed", "5", "--threads", "1"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    dqn_racer.main([*SMALL, "--runs-dir", str(runs), "--run-name", "tiny", "--total-steps", "300",
              "--checkpoint-every", "150", "--eval-every", "150", "--episodes", "2",
              "--eval-laps", "1"])
    return runs / "tiny"


def test_one_row_per_checkpoint_equal_to_dqn_eval(run_dir, tmp_path):
    out = tmp_path / "rows.csv"
    rows = eval_checkpoints.main([str(run_dir), *EVAL, "--csv", str(out)])
    assert [row["step"] for row in rows] == [150, 300], "checkpoints in step order"
    for row in rows:
        total = dqn_racer.main(["--eval", str(run_dir / f"step_{row['step']}.pt"), *EVAL])["total"]
        assert row["mean_turns_completed"] == total["mean_turns_completed"]
        assert (row["episodes_with_a_lap"], row["laps"], row["crashes"]) == (
            total["episodes_with_a_lap"], total["laps"], total["crashes"])
    with open(out, newline="") as f:
        written = list(csv.DictReader(f))
    assert [int(row["step"]) for row in written] == [150, 300]
    assert list(written[0]) == list(eval_checkpoints.COLUMNS)


def test_a_folder_without_checkpoints_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        eval_checkpoints.main([str(tmp_path)])
    assert exit_info.value.code == 2 and "no step_<N>.pt" in capsys.readouterr().err


def test_writes_a_png(run_dir, tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "curve.png"
    eval_checkpoints.main([str(run_dir), *EVAL, "--plot", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rows_from_earlier_csv_files_are_drawn_without_evaluating(run_dir, tmp_path):
    """--rows reads back what --csv wrote (numbers as numbers), for a figure of several runs."""
    first = tmp_path / "first.csv"
    rows = eval_checkpoints.main([str(run_dir), *EVAL, "--csv", str(first)])
    both = tmp_path / "both.csv"
    again = eval_checkpoints.main(["--rows", str(first), str(first), "--csv", str(both)])
    assert again == [{key: row[key] if key == "run" else float(row[key]) for key in row}
                     for row in rows] * 2
    assert len(list(csv.DictReader(open(both)))) == 2 * len(rows)
    older = tmp_path / "older.csv"  # written before the traffic columns existed
    with open(older, "w", newline="") as f:
        writer = csv.DictWriter(f, eval_checkpoints.COLUMNS[:7] + ("mean_speed",),
                                extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    merged = tmp_path / "merged.csv"
    eval_checkpoints.main(["--rows", str(older), str(first), "--csv", str(merged)])
    back = eval_checkpoints.main(["--rows", str(merged)])
    assert "car_collisions" not in back[0] and back[-1]["car_collisions"] == rows[-1][
        "car_collisions"], "a column an older file lacks is written empty and read back absent"
    pytest.importorskip("matplotlib")
    eval_checkpoints.main(["--rows", str(first), "--plot", str(tmp_path / "rows.png")])
    assert (tmp_path / "rows.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rows_of_a_runs_own_evaluations_csv(run_dir):
    """--rows also reads the trainer's evaluations.csv: the same numbers as evaluating the
    checkpoints the way the trainer did (its --episodes, --eval-laps and --eval-seed 100)."""
    rows = eval_checkpoints.main(["--rows", str(run_dir / "evaluations.csv")])
    assert [(row["run"], row["step"], row["episodes"]) for row in rows] == [
        (str(run_dir), 150, 2), (str(run_dir), 300, 2)]
    again = eval_checkpoints.main([str(run_dir), "--episodes", "2", "--eval-laps", "1",
                                   "--seed", "100", "--threads", "1"])
    for key in ("mean_turns_completed", "episodes_with_a_lap", "laps", "crashes"):
        assert [row[key] for row in rows] == [row[key] for row in again], key


def test_an_evaluations_csv_away_from_its_run_is_refused(run_dir, tmp_path, capsys):
    copy = tmp_path / "evaluations.csv"
    copy.write_text((run_dir / "evaluations.csv").read_text())
    with pytest.raises(SystemExit) as exit_info:
        eval_checkpoints.main(["--rows", str(copy)])
    assert exit_info.value.code == 2 and "config.json" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [[], ["runs/x", "--rows", "x.csv"]])
def test_runs_or_rows_but_not_both(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        eval_checkpoints.main(argv)
    assert exit_info.value.code == 2 and "either" in capsys.readouterr().err


def test_a_csv_of_something_else_is_refused(tmp_path, capsys):
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    with pytest.raises(SystemExit) as exit_info:
        eval_checkpoints.main(["--rows", str(other)])
    assert exit_info.value.code == 2 and "not a CSV written by" in capsys.readouterr().err
