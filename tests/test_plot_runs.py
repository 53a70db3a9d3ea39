"""experiments/plot_runs.py: curves over seeds put on one grid, mean and min-max band."""
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import plot_runs  # noqa: E402

HEADER = ("step,episode,episode_reward,rolling_reward,mean_q,loss,epsilon,turns_completed,laps,"
          "steps_per_second\n")


def write_run(folder, rows):
    folder.mkdir()
    lines = [f"{step},{i},0,{reward},,{loss},1,0,0,1\n"
             for i, (step, reward, loss) in enumerate(rows)]
    (folder / "metrics.csv").write_text(HEADER + "".join(lines))
    return str(folder)


def test_on_grid_takes_the_latest_episode_at_or_before_each_step():
    steps, values = np.array([10, 20, 40]), np.array([1.0, 2.0, 3.0])
    got = plot_runs.on_grid(steps, values, np.array([0, 10, 15, 20, 39, 40, 50]))
    assert np.array_equal(got, [np.nan, 1, 1, 2, 2, 3, 3], equal_nan=True)


def test_trailing_mean():
    assert plot_runs.trailing_mean(np.array([1.0, 3.0, 5.0, 7.0]), 2).tolist() == [1, 2, 4, 6]


def test_group_mean_and_band_over_seeds(tmp_path):
    a = write_run(tmp_path / "a", [(0, 0.0, ""), (50, 1.0, 0.5), (100, 2.0, 0.25)])
    b = write_run(tmp_path / "b", [(0, 2.0, ""), (50, 3.0, 1.5), (120, 9.0, 0.75)])
    grid, mean, low, high = plot_runs.group_curves([a, b], "rolling_reward", points=3)
    assert grid.tolist() == [0, 50, 100], "the grid ends at the shortest run's last step"
    assert mean.tolist() == [1.0, 2.0, 2.5], "at step 100: a = 2.0, b still shows its step-50 3.0"
    assert low.tolist() == [0.0, 1.0, 2.0] and high.tolist() == [2.0, 3.0, 3.0]
    grid, mean, _, _ = plot_runs.group_curves([a, b], "loss", points=2)
    assert grid.tolist() == [0, 100] and np.isnan(mean[0]) and mean[1] == (0.25 + 1.5) / 2, (
        "empty loss cells (before learning starts) are skipped: no value yet at step 0")


def test_bad_input_names_the_problem(tmp_path):
    with pytest.raises(ValueError, match="no metrics.csv"):
        plot_runs.read_metric(str(tmp_path), "loss")


def test_writes_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    run = write_run(tmp_path / "s1", [(0, 0.0, ""), (10, 1.0, 0.1)])
    out = tmp_path / "fig.png"
    plot_runs.main(["--group", "demo", run, "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_until_cuts_every_run_at_one_step(tmp_path):
    a = write_run(tmp_path / "a", [(0, 0.0, ""), (50, 1.0, 0.5), (100, 2.0, 0.25)])
    b = write_run(tmp_path / "b", [(0, 2.0, ""), (50, 3.0, 1.5), (120, 9.0, 0.75)])
    grid, mean, _, _ = plot_runs.group_curves([a, b], "rolling_reward", points=2, until=60)
    assert grid.tolist() == [0, 50] and mean.tolist() == [1.0, 2.0], (
        "episodes ending after step 60 are dropped, so both runs end at their step-50 episode")


def test_window_means_average_the_last_steps_of_each_run(tmp_path):
    a = write_run(tmp_path / "a", [(10, 4.0, ""), (80, 1.0, ""), (100, 2.0, "")])
    b = write_run(tmp_path / "b", [(10, 6.0, ""), (70, 3.0, ""), (95, 5.0, ""), (150, 9.0, "")])
    end, means = plot_runs.window_means([a, b], "rolling_reward", window=40)
    assert end == 100, "the shortest run ends at step 100"
    assert means == [1.5, 4.0], "a: episodes at 80 and 100; b: at 70 and 95 (150 is past the end)"
    end, means = plot_runs.window_means([a, b], "rolling_reward", window=40, until=99)
    assert end == 80 and means == [1.0, 3.0], "cut at 99: a ends at 80; a: 80, b: 70 in (40, 80]"
    with pytest.raises(ValueError, match="larger --window"):
        plot_runs.window_means([a, b], "rolling_reward", window=40, until=90)  # b ends at 70


EVALUATIONS = "step,episodes_with_a_lap,mean_speed,diverse_episodes_with_a_lap,diverse_mean_speed\n"


def test_evaluation_metrics_come_from_evaluations_csv(tmp_path):
    """A run folder's evaluations.csv, or such a CSV kept alone, one unsmoothed value per row."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "evaluations.csv").write_text(EVALUATIONS + "10000,1,0.5,2,0.4\n20000,3,0.7,8,0.9\n")
    kept = tmp_path / "old_evaluations.csv"
    kept.write_text(EVALUATIONS + "10000,0,0.1,0,0.2\n20000,1,0.3,4,0.5\n")
    steps, laps = plot_runs.read_metric(str(run), "diverse_episodes_with_a_lap")
    assert steps.tolist() == [10000, 20000] and laps.tolist() == [2, 8]
    grid, mean, low, high = plot_runs.group_curves([str(run), str(kept)], "diverse_mean_speed",
                                                   points=2)
    assert grid.tolist() == [0, 20000] and mean[1] == pytest.approx(0.7)
    assert [low[1], high[1]] == pytest.approx([0.5, 0.9]) and np.isnan(mean[0]), (
        "the band spans both runs; nothing before step 10,000")
    with pytest.raises(ValueError, match="no evaluations.csv"):
        plot_runs.read_metric(str(tmp_path), "mean_speed")


def test_one_panel_per_metric(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    run = tmp_path / "run"
    run.mkdir()
    (run / "evaluations.csv").write_text(EVALUATIONS + "10000,1,0.5,2,0.4\n20000,3,0.7,8,0.9\n")
    out = tmp_path / "fig.png"
    plot_runs.main(["--metric", "diverse_episodes_with_a_lap", "diverse_mean_speed", "--group",
                    "demos", str(run), "--out", str(out)])
    printed = capsys.readouterr().out
    assert "diverse_episodes_with_a_lap over" in printed and "diverse_mean_speed over" in printed
    import matplotlib.image
    assert matplotlib.image.imread(out).shape[0] > 500, "two panels, one above the other"
