"""experiments/study_report.py: the time to drive and the steadiness read off evaluations.csv,
held-out scores from a run folder's cache, and rliable's IQM with its interval."""
import csv
import json
import math
import sys

import numpy as np
import pytest

sys.path.insert(0, "experiments")
import study_report  # noqa: E402


@pytest.fixture(autouse=True)
def few_bootstrap_samples(monkeypatch):
    monkeypatch.setattr(study_report, "BOOTSTRAP_REPS", 500)  # the report's 20,000 take longer


def rows(laps, period=10_000):
    return [{"step": str(period * (i + 1)), "diverse_episodes_with_a_lap": str(n)}
            for i, n in enumerate(laps)]


def test_time_to_drive_and_steadiness_known_answers():
    assert study_report.driving(rows([0, 2, 9, 7, 8, 10]), 60_000, 10_000) == (30_000, 2 / 3), (
        "first 8/10 at 30,000; of the three evaluations after it, 8 and 10 reach 8/10")
    never = study_report.driving(rows([0, 7, 3]), 30_000, 10_000)
    assert never[0] == 40_000 and math.isnan(never[1]), (
        "a run that never drove counts as its total steps plus one evaluation period")
    assert math.isnan(study_report.driving(rows([1, 8]), 20_000, 10_000)[1]), (
        "no evaluation after the first drive: steadiness is undefined")


def make_run(folder, laps, heldout):
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"total_steps": 150_000,
                                                    "eval_every": 10_000}))
    with open(folder / "evaluations.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, ["step", "diverse_episodes_with_a_lap"])
        writer.writeheader()
        writer.writerows(rows(laps))
    for label, n in heldout.items():
        (folder / f"heldout_{label}.json").write_text(json.dumps(
            {"episodes": 40, "episodes_with_a_lap": n}))


def test_run_scores_reads_the_cache_and_scores_a_longer_run_at_a_step(tmp_path):
    make_run(tmp_path / "a_s1", [0, 0, 0, 0, 0, 0, 8, 9, 3, 10, 10, 10, 10, 10, 10],
             {"step_50000": 4, "step_75000": 30, "step_100000": 38, "last": 40})
    scores = study_report.run_scores(str(tmp_path / "a_s1"))
    assert scores == {"laps_50k": 0.1, "laps_75k": 0.75, "laps_last": 1.0,
                      "time_to_drive": 70_000, "steady": 7 / 8}
    early = study_report.run_scores(str(tmp_path / "a_s1"), until=100_000)
    assert early["laps_last"] == 38 / 40 and early["steady"] == 2 / 3, (
        "scored at step 100,000: that step's weights and the evaluations up to it")


def test_a_screen_run_continued_by_a_longer_study_is_scored_at_the_screens_end(tmp_path):
    """The screen (75,000 steps) reads a run that the confirmation took on to 150,000: its score
    at 75,000 comes from step_75000's weights, not from last.pt, which now holds 150,000's."""
    make_run(tmp_path / "a_s1", [0] * 6 + [8, 9, 3, 10, 10, 10, 10, 10, 10],
             {"step_50000": 4, "step_75000": 30, "last": 40})
    (tmp_path / "a_s1" / "summary.json").write_text(json.dumps({"step": 150_000}))
    config = {"total_steps": 75_000, "eval_every": 10_000}  # the screen's trial settings
    screen = study_report.run_scores(str(tmp_path / "a_s1"), 75_000, config)
    assert screen["laps_last"] == 30 / 40 and screen["time_to_drive"] == 70_000
    (tmp_path / "a_s1" / "config.json").write_text(json.dumps(config))  # as --resume leaves it
    assert study_report.run_scores(str(tmp_path / "a_s1"))["laps_last"] == 1.0, (
        "by default a run is scored at the step its summary.json reached")


def test_iqm_and_its_bootstrap_interval():
    pytest.importorskip("rliable", reason="the interval estimates need the `plots` extra")
    runs = [{"laps_last": v} for v in (0.1, 0.5, 0.6, 0.7, 1.0)]
    iqm, low, high = study_report.interval_estimates({"a": runs}, "laps_last")["a"]
    assert iqm == pytest.approx(0.6), "the IQM of 5 runs is the mean of the middle 3"
    assert low < iqm < high and 0.1 <= low and high <= 1.0


def test_probability_of_improvement_counts_pairs_of_runs():
    """P(X > Y) over the 2 x 2 pairs of runs: 0.9 beats 0.8 and 0.7, 0.8 ties 0.8 (a half) and
    beats 0.7: 3.5 of 4. Only variants outside `against` are compared with those in it."""
    pytest.importorskip("rliable", reason="the interval estimates need the `plots` extra")
    groups = {"base": [{"laps_last": v} for v in (0.8, 0.7)],
              "new": [{"laps_last": v} for v in (0.9, 0.8)]}
    estimates = study_report.improvement_estimates(groups, ["base"])
    assert list(estimates) == [("new", "base")]
    p, low, high = estimates["new", "base"]
    assert p == pytest.approx(0.875) and 0.0 <= low <= p <= high <= 1.0
    lines, _ = study_report.report_lines(groups)
    assert any(line.startswith("  P(new > base) = 0.88 [") for line in lines), (
        "the report compares each variant with the first")


def test_report_compares_steadiness_run_against_run():
    """Steadiness is compared as the final laps are: 1.0 and 1.0 against 1.0 and 0.5 are two ties
    (a half each) and two wins, 3 of 4. Time to drive is not (fewer steps is better)."""
    pytest.importorskip("rliable", reason="the interval estimates need the `plots` extra")
    groups = {"base": [{"laps_last": 0.9, "steady": v} for v in (1.0, 0.5)],
              "new": [{"laps_last": 0.9, "steady": v} for v in (1.0, 1.0)]}
    lines, _ = study_report.report_lines(groups)
    at = lines.index("probability of improvement, steady: P(a run of X is steadier than one "
                     "of Y) [95% interval]")
    assert lines[at + 1].startswith("  P(new > base) = 0.75 ["), lines[at:]
    assert not any("time_to_drive:" in line for line in lines)


def test_write_outputs_table_and_figure(tmp_path):
    pytest.importorskip("rliable", reason="the report's intervals need the `plots` extra")
    pytest.importorskip("matplotlib", reason="the report's figure needs the `plots` extra")
    groups = {"a": [{"run": f"a_s{i}", "laps_50k": 0.1 * i, "laps_75k": 0.2 * i,
                     "laps_last": 0.25 * i, "time_to_drive": 10_000 * i, "steady": 1.0}
                    for i in range(1, 4)],
              "b": [{"run": "b_s1", "laps_50k": None, "laps_75k": 0.5, "laps_last": 0.5,
                     "time_to_drive": 40_000, "steady": np.nan}]}
    lines = study_report.write_outputs(groups, str(tmp_path / "study"))
    assert (tmp_path / "study_rliable.png").stat().st_size > 0
    with open(tmp_path / "study_heldout.csv") as f:
        table = list(csv.DictReader(f))
    assert [row["run"] for row in table] == ["a_s1", "a_s2", "a_s3", "b_s1"]
    assert any("laps_last" in line and "0.500 [" in line and "runs: 0.250, 0.500, 0.750" in line
               for line in lines), "the IQM of three runs is their mean, with the runs beside it"


def test_the_command_names_runs_as_the_sweep_does_so_compare_reads_them(tmp_path):
    """study_report.py's table names a run by its folder (peer_s4, not the path given), as the
    sweep's report does, so a later study's `compare` finds its seeds."""
    pytest.importorskip("rliable", reason="the report's intervals need the `plots` extra")
    pytest.importorskip("matplotlib", reason="the report's figure needs the `plots` extra")
    for seed, last in ((4, 34), (5, 33)):
        make_run(tmp_path / f"peer_s{seed}", [0] * 10 + [8] * 5,
                 {"step_50000": 8, "step_75000": 6, "last": last})
    study_report.main([str(tmp_path / "peer_s4"), str(tmp_path / "peer_s5") + "/",
                       "--out", str(tmp_path / "later")])
    groups = study_report.read_heldout(str(tmp_path / "later_heldout.csv"), ["peer"], [4, 5])
    assert [run["run"] for run in groups["peer"]] == ["peer_s4", "peer_s5"]
    assert [run["laps_last"] for run in groups["peer"]] == [34 / 40, 33 / 40]
