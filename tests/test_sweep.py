"""experiments/sweep.py: a tiny sweep on a local Ray instance runs, survives a killed trial,
does no work the second time; bad sweep files stop it before anything starts."""
import csv
import importlib.util
import json
import math
import os
import pathlib
import signal
import sys
import threading
import time

import pytest

ray = pytest.importorskip("ray")
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import dqn_racer  # noqa: E402
import sweep  # noqa: E402

TINY = """\
seeds = [1, 2]
flags = '''--total-steps 300 --learning-starts 100 --replay-size 1000 --obs-size 36
           --checkpoint-every 100'''

[variants]
a = ""
b = "--learning-rate 1e-3"

[evaluation]
flags = "--eval-every 100 --episodes 1 --eval-laps 1"
columns = ["mean_turns_completed", "crashes"]

[[figures]]
out = "tiny.png"
smooth = 2
window = 300
groups = { A = "a", B = "b" }
"""


def write(folder, name, text):
    path = folder / name
    path.write_text(text)
    return str(path)


def trainer_pids(marker):
    """Pids of the trainer processes whose command line holds `marker` (a test's own tmp path)
    and `--run-name b_s2`: processes this test started through the sweep."""
    pids = []
    for entry in os.listdir("/proc"):
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                words = f.read().decode().split("\0")
        except (OSError, ValueError):
            continue
        if (any(marker in word for word in words) and "b_s2" in words
                and any(word.endswith("dqn_racer.py") for word in words)):
            pids.append(int(entry))
    return pids


def kill_when_saved(folder, marker, killed):
    """SIGKILL trial b_s2's trainer once it has saved its first resume file (mid-run)."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not killed:
        if sweep.resume_file(folder) and not sweep.finished(folder, 300):
            for pid in trainer_pids(marker):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
        time.sleep(0.05)


def snapshot(folder):
    return {path: (path.stat().st_mtime_ns, path.stat().st_size)
            for path in pathlib.Path(folder).rglob("*") if path.is_file()}


@pytest.mark.skipif(sys.platform != "linux", reason="finds the trainer to kill in /proc")
def test_tiny_sweep_survives_a_killed_trial_and_then_does_no_work(tmp_path, local_ray, capsys,
                                                                  monkeypatch):
    spec = write(tmp_path, "tiny.toml", TINY)
    runs = tmp_path / "runs"
    killed = []
    killer = threading.Thread(target=kill_when_saved,
                              args=(str(runs / "tiny" / "b_s2"), str(tmp_path), killed))
    killer.start()
    code = sweep.main([spec, "--runs-dir", str(runs), "--progress-every", "5"])
    killer.join()
    out = capsys.readouterr().out
    assert code == 0, out
    assert killed, "the trainer of b_s2 was not found to kill"

    folders = sorted(path.name for path in (runs / "tiny").iterdir() if path.is_dir())
    assert folders == ["a_s1", "a_s2", "b_s1", "b_s2"]
    for name in folders:
        summary = json.loads((runs / "tiny" / name / "summary.json").read_text())
        assert summary["step"] == 300 and summary["interrupted"] is False
    # the killed trial went on from its resume file, not from the start
    log = (runs / "tiny" / "b_s2" / "sweep.log").read_text()
    assert "== exit -9" in log and "== attempt 2" in log
    assert "--resume " + str(runs / "tiny" / "b_s2") in log.split("== attempt 2")[1]

    # the trials table says which trial was resumed, at which step, after how many attempts
    with open(runs / "tiny" / "tiny_trials.csv", newline="") as f:
        trials = {(row["variant"], row["seed"]): row for row in csv.DictReader(f)}
    resumed_at = json.loads((runs / "tiny" / "b_s2" / "summary.json").read_text())[
        "resumed_at_steps"]
    assert resumed_at and trials["b", "2"]["resumed_at_steps"] == " ".join(map(str, resumed_at))
    assert trials["b", "2"]["attempts"] == "2" and trials["b", "2"]["finished"] == "True"
    assert all(row["resumed_at_steps"] == "" and row["attempts"] == "1"
               for key, row in trials.items() if key != ("b", "2"))
    assert f"tiny: resumed trials (steps): b_s2 at {' '.join(map(str, resumed_at))}" in out

    with open(runs / "tiny" / "tiny_evaluations.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert list(table[0])[:4] == ["sweep", "variant", "seed", "step"]
    assert {"mean_turns_completed", "laps", "crashes", "mean_speed"} <= set(table[0])
    # evaluations at steps 200 and 300 (learning starts at 100) of each of the 4 trials
    assert sorted((row["variant"], row["seed"], row["step"]) for row in table) == [
        (v, s, step) for v in "ab" for s in "12" for step in ("200", "300")]
    assert all(row["sweep"] == "tiny" for row in table)
    if importlib.util.find_spec("matplotlib"):
        assert (runs / "tiny" / "tiny.png").stat().st_size > 0
    else:
        assert "tiny.png not drawn: No module named 'matplotlib'" in out
    # the summary: variant a's mean crashes at its last evaluation, over both seeds
    last = {s: [row for row in table if row["variant"] == "a" and row["seed"] == s][-1]
            for s in "12"}
    crashes = [float(last[s]["crashes"]) for s in "12"]
    line = next(line for line in out.splitlines() if line.startswith("a "))
    assert f"{sum(crashes) / 2:.3g} ({min(crashes):.3g}-{max(crashes):.3g})" in line

    # again: every trial is finished, so nothing reaches Ray and no run file changes
    before = {path: stamp for path, stamp in snapshot(runs / "tiny").items()
              if path.parent != runs / "tiny"}

    def no_work(*_args, **_kwargs):
        raise AssertionError("the second invocation started trials")

    monkeypatch.setattr(sweep, "run_on_ray", no_work)
    assert sweep.main([spec, "--runs-dir", str(runs)]) == 0
    assert "4 trials: 4 finished, 0 to run" in capsys.readouterr().out
    after = {path: stamp for path, stamp in snapshot(runs / "tiny").items()
             if path.parent != runs / "tiny"}
    assert after == before


FAILING_TRAINER = """\
import sys
print("boom: the disk is full")
sys.exit(2 if sys.argv[sys.argv.index("--run-name") + 1].startswith("bad_input") else 3)
"""


def test_failed_trials_are_retried_a_bounded_number_of_times_and_reported(tmp_path, local_ray,
                                                                          capsys, monkeypatch):
    monkeypatch.setattr(sweep, "TRAINER", write(tmp_path, "trainer.py", FAILING_TRAINER))
    spec = write(tmp_path, "fails.toml", 'seeds = [1]\n[variants]\ncrash = ""\n'
                 'bad_input = "--no-double"\n')
    assert sweep.main([spec, "--runs-dir", str(tmp_path), "--retries", "1"]) == 1
    out = capsys.readouterr().out
    assert "failed: fails/crash_s1: exit 3 in attempt 2: boom: the disk is full" in out
    assert "failed: fails/bad_input_s1: exit 2 in attempt 1: boom: the disk is full" in out
    crash_log = (tmp_path / "fails" / "crash_s1" / "sweep.log").read_text()
    assert crash_log.count("== attempt") == 2  # no resume file: both attempts started afresh
    assert crash_log.count("--resume") == 0
    assert (tmp_path / "fails" / "bad_input_s1" / "sweep.log").read_text().count("== attempt") == 1


BAD = {
    "unknown flag": (TINY.replace('b = "--learning-rate 1e-3"', 'b = "--lerning-rate 1e-3"'),
                     "variant 'b': unrecognized arguments: --lerning-rate 1e-3"),
    "bad value": (TINY.replace('b = "--learning-rate 1e-3"', 'b = "--obs-size 10"'),
                  "variant 'b': --obs-size must be >= 36"),
    "missing seeds": (TINY.replace("seeds = [1, 2]\n", ""), "'seeds' must be a list"),
    "seed twice": (TINY.replace("seeds = [1, 2]", "seeds = [1, 1]"), "a seed is listed twice"),
    "duplicate variant": (TINY.replace('a = ""', 'a = ""\na = "--no-double"'),
                          "not valid TOML (Cannot overwrite a value"),
    "unknown key": (TINY.replace("seeds =", "threads = 2\nseeds ="), "unknown key 'threads'"),
    "set by the sweep": (TINY.replace('a = ""', 'a = "--seed 5"'),
                         "variant 'a': --seed is set by the sweep"),
    "figure of no variant": (TINY.replace('B = "b"', 'B = "c"'), "figure 1: no variant 'c'"),
    "an unbalanced quote": (TINY.replace('b = "--learning-rate 1e-3"', """b = "--track 'v2" """),
                            "variant 'b': No closing quotation"),
    "a variant asking for help": (TINY.replace('b = "--learning-rate 1e-3"', 'b = "--help"'),
                                  "variant 'b': unrecognized arguments: --help"),
    "a figure outside --out": (TINY.replace('out = "tiny.png"', 'out = "../../tiny.png"'),
                               "figure 1: 'out' must be the name of a .png file"),
    "figures that are no tables": ("figures = [5]\n" + TINY.split("[[figures]]")[0],
                                   "figure 1 must be a table"),
    "groups as a list": (TINY.replace('groups = { A = "a", B = "b" }', 'groups = ["a"]'),
                         "figure 1: 'groups' must be a table"),
    "resources that are no table": ("resources = 5\n" + TINY, "[resources] must be a table"),
    "evaluation that is no table": ("evaluation = 5\n" + TINY.split("[evaluation]")[0]
                                    + "[[figures]]" + TINY.split("[[figures]]")[1],
                                    "[evaluation] must be a table"),
}


@pytest.mark.parametrize("case", BAD)
def test_a_bad_sweep_file_is_one_line_and_exit_2_before_any_trial(case, tmp_path, capsys,
                                                                   monkeypatch):
    text, message = BAD[case]
    monkeypatch.setattr(sweep, "run_on_ray", lambda *_, **__: pytest.fail("a trial was started"))
    assert sweep.main([write(tmp_path, "bad.toml", text), "--runs-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("sweep.py: error: ")
    assert message in err
    assert not (tmp_path / "bad").exists()


def test_a_run_folder_of_other_settings_is_refused(tmp_path, capsys):
    spec = write(tmp_path, "tiny.toml", TINY)
    folder = tmp_path / "tiny" / "b_s1"
    folder.mkdir(parents=True)
    trial = sweep.load_sweep(spec, str(tmp_path)).trials[2]
    (folder / "config.json").write_text(json.dumps({**trial.settings, "learning_rate": 1e-4}))
    assert sweep.main([spec, "--runs-dir", str(tmp_path), "--dry-run"]) == 2
    assert "was run with --learning-rate 0.0001, the sweep asks 0.001" in capsys.readouterr().err


def test_a_folder_from_before_a_setting_existed_is_that_settings_old_value(tmp_path, capsys):
    """A config.json written before Args had target_tau (Polyak averaging) holds no such key: the
    run trained with hard copies, so it is the trial of tau 0 and not of any other tau. (Such a
    run also had one-step targets and a constant learning rate, the defaults before n = 3 and
    --lr-decay-start 50000.)"""
    one_step = TINY.replace("--checkpoint-every 100",
                            "--checkpoint-every 100 --n-step 1 --lr-decay-start 0")
    spec = write(tmp_path, "tiny.toml", one_step)
    folder = tmp_path / "tiny" / "a_s1"
    folder.mkdir(parents=True)
    trial = sweep.load_sweep(spec, str(tmp_path)).trials[0]
    old = {key: value for key, value in trial.settings.items()
           if key not in dqn_racer.plumbing.ADDED_SETTINGS}
    (folder / "config.json").write_text(json.dumps(old))
    assert sweep.main([spec, "--runs-dir", str(tmp_path), "--dry-run"]) == 0
    polyak = write(tmp_path, "tiny.toml", one_step.replace('a = ""', 'a = "--target-tau 0.01"'))
    assert sweep.main([polyak, "--runs-dir", str(tmp_path), "--dry-run"]) == 2
    assert "was run with --target-tau 0.0, the sweep asks 0.01" in capsys.readouterr().err


def test_a_longer_study_continues_a_shorter_studys_runs_and_the_other_way_round(tmp_path,
                                                                                capsys):
    """A 5-seed confirmation continues the screen's runs: a folder trained to 300 steps is the
    trial of 600 (resumed with --total-steps 600), and once trained to 600 it is still the
    finished trial of 300. Two sweep files that give a folder other settings besides the length
    are refused."""
    screen = write(tmp_path, "screen.toml", 'runs = "tiny"\n' + TINY)
    longer = TINY.replace("--total-steps 300", "--total-steps 600")
    confirm = write(tmp_path, "confirm.toml", 'runs = "tiny"\n' + longer)
    trial = sweep.load_sweep(screen, str(tmp_path)).trials[0]
    os.makedirs(trial.folder)
    with open(os.path.join(trial.folder, "config.json"), "w") as f:
        json.dump(trial.settings, f)
    open(os.path.join(trial.folder, "resume.pt"), "wb").close()
    both = sweep.distinct_trials([sweep.load_sweep(screen, str(tmp_path)),
                                  sweep.load_sweep(confirm, str(tmp_path))])
    assert [t.settings["total_steps"] for t in both] == [600] * 4
    assert sweep.main([confirm, "--runs-dir", str(tmp_path), "--dry-run"]) == 0
    assert f"--resume {trial.folder} --total-steps 600 " in capsys.readouterr().out
    with open(os.path.join(trial.folder, "config.json"), "w") as f:
        json.dump({**trial.settings, "total_steps": 600}, f)
    with open(os.path.join(trial.folder, "summary.json"), "w") as f:
        json.dump({"step": 600, "interrupted": False}, f)
    assert sweep.main([screen, "--runs-dir", str(tmp_path), "--dry-run"]) == 0
    assert "tiny/a_s1 finished" in capsys.readouterr().out
    other = write(tmp_path, "other.toml", 'runs = "tiny"\n'
                  + longer.replace('b = "--learning-rate 1e-3"', 'b = "--learning-rate 1e-2"'))
    with pytest.raises(sweep.SweepError, match="different settings"):
        sweep.distinct_trials([sweep.load_sweep(screen, str(tmp_path)),
                               sweep.load_sweep(other, str(tmp_path))])


def test_next_step_after_an_attempt():
    assert sweep.next_step(0, True, True, 1, 3) == "done"
    assert sweep.next_step(-9, True, True, 4, 3) == "done"  # killed after it wrote summary.json
    assert sweep.next_step(2, False, True, 1, 3) == "failed"  # bad input fails again
    assert sweep.next_step(130, False, True, 1, 3) == "resume"
    assert sweep.next_step(0, False, True, 1, 3) == "resume"  # interrupted, older trainer
    assert sweep.next_step(-9, False, False, 1, 3) == "restart"
    assert sweep.next_step(None, False, True, 3, 3) == "resume"  # Ray lost the worker
    assert sweep.next_step(1, False, True, 4, 3) == "failed"  # 1 + 3 attempts used


def test_finished_needs_an_uninterrupted_summary_at_the_total_or_one_past_it(tmp_path):
    def summary(**fields):
        (tmp_path / "summary.json").write_text(json.dumps(fields))
        return sweep.finished(str(tmp_path), 300)

    assert not sweep.finished(str(tmp_path), 300)
    assert summary(step=300, interrupted=False)
    assert not summary(step=300, interrupted=True)
    assert not summary(step=299, interrupted=False)
    assert summary(step=450, interrupted=True), "a longer study's run, stopped past 300"
    (tmp_path / "summary.json").write_text('{"step": 30')
    assert not sweep.finished(str(tmp_path), 300)


def test_trainer_command_resumes_from_either_resume_file(tmp_path):
    flags = ["--seed", "1"]
    start = sweep.trainer_command(str(tmp_path), flags, 2, "cpu", 300)
    assert start[2:] == ["--seed", "1", "--threads", "2", "--device", "cpu"]
    (tmp_path / "resume.state").write_bytes(b"")
    resume = sweep.trainer_command(str(tmp_path), flags, 2, "cuda", 300)
    assert resume[2:] == ["--resume", str(tmp_path), "--total-steps", "300",
                          "--threads", "2", "--device", "cuda"]
    (tmp_path / "resume.pt").write_bytes(b"")
    assert sweep.resume_file(str(tmp_path)) == str(tmp_path / "resume.pt")


def test_latest_row_skips_nothing_and_refuses_a_half_written_line(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("step,steps_per_second\n" + "".join(f"{i},{i / 2}\n" for i in range(2000)))
    assert sweep.latest_row(str(path)) == {"step": "1999", "steps_per_second": "999.5"}
    path.write_text("step,steps_per_second\n10,5.0\n20")
    assert sweep.latest_row(str(path)) is None
    assert sweep.latest_row(str(tmp_path / "none.csv")) is None


def test_an_attempt_of_a_stopped_sweep_starts_no_trainer(tmp_path, local_ray):
    ray.cloudpickle.register_pickle_by_value(sweep)  # as run_on_ray: workers cannot import it
    flag = ray.remote(sweep.StopFlag).remote()
    assert not ray.get(flag.is_set.remote())  # started (on a busy machine that takes a while)
    assert not sweep.stop_requested(flag)
    ray.get(flag.stop.remote())
    code, summary, _ = sweep.run_attempt(str(tmp_path), ["--seed", "1"], 1, "cpu", 300, 1, flag)
    assert code is None and summary == {}
    assert not (tmp_path / "sweep.log").exists()  # no trainer was started


def test_progress_counts_a_trial_running_once_its_metrics_moved_since_submission(tmp_path):
    """Two looks a second apart, with no new row in between, still see both trainers running;
    the ETA is all steps left over the running trials' summed steps/s:
    (1,000 + 3,000 + 4,000 not started) / (10 + 30) = 200 s, 3 min."""
    spec = write(tmp_path, "progress.toml", 'seeds = [1, 2, 3]\nflags = "--total-steps 4000"\n'
                                            '[variants]\nbase = ""\n')
    trials = sweep.load_sweep(spec, str(tmp_path)).trials

    def metrics(trial, step, steps_per_second):
        os.makedirs(trial.folder, exist_ok=True)
        with open(os.path.join(trial.folder, "metrics.csv"), "w") as f:
            f.write(f"step,steps_per_second\n{step},{steps_per_second}\n")

    progress = sweep.Progress(total=3, done=0)
    metrics(trials[1], 500, 99.0)  # a resumed trial: its old row does not make it running
    for trial in trials:
        progress.watch(trial)
    assert "0 running, 3 starting or waiting" in progress.line(trials)
    metrics(trials[0], 3000, 10.0)
    metrics(trials[1], 1000, 30.0)
    for _ in range(2):
        line = progress.line(trials)
        assert "0/3 done, 2 running, 1 starting or waiting, 0 failed" in line, line
        assert line.endswith("ETA 3 min"), line
    assert sweep.duration(100) == "2 min" and sweep.duration(3 * 3600 + 61) == "3 h 01 min"


def test_driving_table_known_answers(tmp_path):
    """Time to drive is the first evaluation with a full lap in >= 8 of 10 episodes; a seed that
    never drives counts as later than any that does (median of 80k, 90k, 120k and never: the
    mean of 90k and 120k); 'after 100,000' counts the evaluations past it that reach 8/10."""
    spec = write(tmp_path, "drive.toml", 'seeds = [1, 2, 3, 4]\nflags = "--episodes 10"\n'
                                         '[variants]\nbase = ""\n')
    loaded = sweep.load_sweep(spec, str(tmp_path))
    laps = {1: [5, 8, 9, 7, 8], 2: [9, 3, 7, 6, 2], 3: [2, 4, 6, 7, 9], 4: [1, 2, 3, 4, 5]}
    for trial in loaded.trials:  # diverse laps at steps 80k-120k; from the line always 10
        os.makedirs(trial.folder)
        with open(os.path.join(trial.folder, "evaluations.csv"), "w", newline="") as f:
            writer = csv.DictWriter(f, ["step", "episodes_with_a_lap",
                                        "diverse_episodes_with_a_lap"])
            writer.writeheader()
            for step, value in zip(range(80_000, 130_000, 10_000), laps[trial.seed]):
                writer.writerow({"step": step, "episodes_with_a_lap": 10,
                                 "diverse_episodes_with_a_lap": value})
    lines = sweep.driving_table(loaded, set(loaded.trials))
    diverse = next(line for line in lines if " diverse " in line)
    line = next(line for line in lines if " line " in line)
    assert "105,000 (90,000, 80,000, 120,000, never)" in diverse
    assert "2/8 (1/2, 0/2, 1/2, 0/2)" in diverse and "8/10, 2/10, 9/10, 5/10" in diverse
    assert "80,000 (80,000, 80,000, 80,000, 80,000)" in line and "8/8" in line
    assert len(sweep.driving_table(loaded, set())) == 2, "unfinished trials: a header, no rows"


def test_report_writes_the_finished_trials_tables_and_runs_nothing(tmp_path, capsys):
    """--report on a sweep with one finished trial (a at seed 1, written by hand) and three
    that never started: the tables hold that trial's evaluations, the driving table its time to
    drive, and no run folder is created for the others."""
    spec = write(tmp_path, "tiny.toml", TINY)
    trial = sweep.load_sweep(spec, str(tmp_path)).trials[0]
    os.makedirs(trial.folder)
    (pathlib.Path(trial.folder) / "summary.json").write_text(
        json.dumps({"step": 300, "interrupted": False}))
    with open(os.path.join(trial.folder, "evaluations.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, ["step", "mean_turns_completed", "crashes",
                                    "episodes_with_a_lap"])
        writer.writeheader()
        writer.writerow({"step": 100, "mean_turns_completed": 3.0, "crashes": 1,
                         "episodes_with_a_lap": 0})
        writer.writerow({"step": 200, "mean_turns_completed": 40.0, "crashes": 0,
                         "episodes_with_a_lap": 1})
    out = tmp_path / "out"
    assert sweep.main([spec, "--runs-dir", str(tmp_path), "--out", str(out), "--report"]) == 0
    printed = capsys.readouterr().out
    assert "4 trials: 1 finished, 3 not finished" in printed
    with open(out / "tiny_evaluations.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(row["variant"], row["seed"], row["step"]) for row in rows] == [
        ("a", "1", "100"), ("a", "1", "200")]
    line = next(line for line in printed.splitlines()
                if line.startswith("a ") and " line " in line)
    assert "200 (200)" in line, line  # one episode: 80% of it is 1 lap, first at step 200
    assert sorted(os.listdir(tmp_path / "tiny")) == ["a_s1"]
    assert "tiny.png not drawn: 3 of its trials have not finished" in printed


def test_report_and_dry_run_together_are_refused(tmp_path, capsys):
    spec = write(tmp_path, "tiny.toml", TINY)
    with pytest.raises(SystemExit) as stopped:
        sweep.main([spec, "--runs-dir", str(tmp_path), "--report", "--dry-run"])
    assert stopped.value.code == 2
    assert "--dry-run and --report: choose one" in capsys.readouterr().err


def test_a_sweep_file_that_is_not_utf8_is_one_line_and_exit_2(tmp_path, capsys):
    path = tmp_path / "latin.toml"
    path.write_bytes(TINY.encode() + "# caf\u00e9\n".encode("latin-1"))
    assert sweep.main([str(path), "--runs-dir", str(tmp_path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "not UTF-8" in err, err


@pytest.mark.parametrize("text", ["[1, 2]", "{"])
def test_a_run_folder_whose_config_is_not_a_run_s_is_one_line_and_exit_2(tmp_path, capsys,
                                                                         text):
    spec = write(tmp_path, "tiny.toml", TINY)
    folder = tmp_path / "tiny" / "a_s1"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(text)
    assert sweep.main([spec, "--runs-dir", str(tmp_path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "config.json" in err, err


def finished_trial_with_evaluations(tmp_path, lines, counted):
    """Trial a_s1 of TINY, finished (summary.json) with these evaluations.csv lines, its
    summary counting the bytes of the first `counted` of them (the header included)."""
    spec = write(tmp_path, "tiny.toml", TINY)
    trial = sweep.load_sweep(spec, str(tmp_path)).trials[0]
    os.makedirs(trial.folder)
    text = "".join(line + "\n" for line in lines)
    (pathlib.Path(trial.folder) / "evaluations.csv").write_text(text)
    written = len("".join(line + "\n" for line in lines[:counted]).encode())
    (pathlib.Path(trial.folder) / "summary.json").write_text(
        json.dumps({"step": 300, "interrupted": False, "evaluations_bytes": written}))
    return spec


def test_a_row_added_after_a_trial_finished_is_not_reported(tmp_path, capsys):
    header = "step,mean_turns_completed,crashes"
    spec = finished_trial_with_evaluations(tmp_path, [header, "200,3.0,1", "300,5.0,0",
                                                      "400,99.0,0"], counted=3)
    out = tmp_path / "out"
    assert sweep.main([spec, "--runs-dir", str(tmp_path), "--out", str(out), "--report"]) == 0
    with open(out / "tiny_evaluations.csv", newline="") as f:
        steps = [row["step"] for row in csv.DictReader(f)]
    assert steps == ["200", "300"], "the row appended after the run ended must be left out"


def test_a_run_a_longer_study_continued_is_reported_to_the_trials_own_end(tmp_path, capsys):
    """TINY's trial a_s1 (300 steps) whose run a longer study took on to 500 steps: its rows
    after step 300 belong to the other study."""
    header = "step,mean_turns_completed,crashes"
    spec = finished_trial_with_evaluations(
        tmp_path, [header, "200,3.0,1", "300,5.0,0", "400,7.0,0", "500,9.0,0"], counted=5)
    summary = pathlib.Path(tmp_path, "tiny", "a_s1", "summary.json")
    summary.write_text(summary.read_text().replace('"step": 300', '"step": 500'))
    out = tmp_path / "out"
    assert sweep.main([spec, "--runs-dir", str(tmp_path), "--out", str(out), "--report"]) == 0
    with open(out / "tiny_evaluations.csv", newline="") as f:
        assert [row["step"] for row in csv.DictReader(f)] == ["200", "300"]


def test_a_short_row_in_a_trials_evaluations_is_one_line_and_exit_2(tmp_path, capsys):
    header = "step,mean_turns_completed,crashes"
    spec = finished_trial_with_evaluations(tmp_path, [header, "200,3.0,1", "300"], counted=3)
    assert sweep.main([spec, "--runs-dir", str(tmp_path), "--report"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "evaluations.csv line 3" in err, err


@pytest.mark.skipif(sys.platform == "win32", reason="run folders are locked with fcntl")
def test_a_trial_whose_folder_another_writer_holds_is_refused_at_once(tmp_path, local_ray):
    """A second copy of a sweep: its trial's trainer finds the run folder held by the first's
    and ends with exit 2 and one line, before it writes anything into the folder."""
    import fcntl

    ray.cloudpickle.register_pickle_by_value(sweep)  # as run_on_ray: workers cannot import it
    spec = write(tmp_path, "tiny.toml", TINY)
    trial = sweep.load_sweep(spec, str(tmp_path)).trials[0]
    os.makedirs(trial.folder)
    flag = ray.remote(sweep.StopFlag).remote()  # the second sweep's, never set
    with open(os.path.join(trial.folder, "lock"), "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # as the first sweep's trainer holds it
        code, _, _ = sweep.run_attempt(trial.folder, trial.flags, 1, "cpu", 300, 1, flag)
    assert code == 2
    assert "in use" in sweep.last_words(trial.folder)
    assert sorted(os.listdir(trial.folder)) == ["lock", "sweep.log"]


COMPARED = """\
variant,run,laps_50k,laps_75k,laps_last,time_to_drive,steady
base,base_s1,0.5,0.6,0.6,40000,1.0
base,base_s2,0.7,0.8,0.8,30000,0.5
base,base_s9,1.0,1.0,1.0,10000,1.0
peer,peer_s1,0.1,,0.2,85000,nan
"""


def compare_study(tmp_path, compare):
    table = write(tmp_path, "earlier_heldout.csv", COMPARED)
    return write(tmp_path, "new.toml", 'seeds = [1, 2]\nflags = "--total-steps 75000"\n'
                                       f'compare = {compare.replace("TABLE", table)}\n'
                                       '[variants]\nnew = "--n-step 3"\n')


def test_compare_reads_an_earlier_studys_runs_of_the_same_seeds(tmp_path, monkeypatch):
    """A study compared with an earlier report's runs instead of running them again: only the
    study's seeds are read (base_s9 is left out), the scores as written ('' a missing
    checkpoint, nan undefined), and the first compared variant is the default the report's
    probability of improvement is taken against."""
    pytest.importorskip("rliable", reason="the held-out report needs the `plots` extra")
    import study_report

    monkeypatch.setattr(study_report, "BOOTSTRAP_REPS", 500)  # the report's 20,000 take minutes
    spec = compare_study(tmp_path, '{file = "TABLE", variants = ["base", "peer"]}')
    loaded = sweep.load_sweep(spec, str(tmp_path))
    assert [run["run"] for run in loaded.compared["base"]] == ["base_s1", "base_s2"]
    peer = loaded.compared["peer"][0]
    assert peer["laps_75k"] is None and math.isnan(peer["steady"]) and peer["laps_last"] == 0.2
    for trial, laps in zip(loaded.trials, (36, 32)):  # finished by hand, held-out scores cached
        os.makedirs(trial.folder)
        (pathlib.Path(trial.folder) / "config.json").write_text(json.dumps(trial.settings))
        (pathlib.Path(trial.folder) / "summary.json").write_text(json.dumps({"step": 75_000}))
        for label in ("step_50000", "last"):
            (pathlib.Path(trial.folder) / f"heldout_{label}.json").write_text(json.dumps(
                {"episodes": 40, "episodes_with_a_lap": laps}))
    lines = sweep.heldout_report(loaded, set(loaded.trials), str(tmp_path / "out"))
    with open(tmp_path / "out" / "new_heldout.csv") as f:
        runs = [(row["variant"], row["run"], row["laps_last"]) for row in csv.DictReader(f)]
    assert runs == [("new", "new_s1", "0.9"), ("new", "new_s2", "0.8"),
                    ("base", "base_s1", "0.6"), ("base", "base_s2", "0.8"),
                    ("peer", "peer_s1", "0.2")]
    assert any(line.startswith("  P(new > base) = 0.88 [") for line in lines), (
        "0.9 beats 0.6 and 0.8, 0.8 beats 0.6 and ties 0.8: 3.5 of 4 pairs")
    assert any(line.startswith("  P(new > peer) = 1.00 [") for line in lines)


@pytest.mark.parametrize("compare, message", [
    ('{file = "nowhere.csv", variants = ["base"]}', r"compare: .*nowhere.csv: No such file"),
    ('{file = "TABLE", variants = ["default"]}', r"no variant 'default' \(it holds base, peer\)"),
    ('{file = "TABLE", variants = ["new"]}', r"compare's \['new'\] is also a variant"),
    ('{file = "TABLE"}', r"compare needs variants"),
    ('{file = "TABLE", variants = ["base"], seeds = [1]}', r"unknown key"),
    ('"TABLE"', r"'compare' must be a table"),
    ('[]', r"'compare' must be a table .* or a list of them"),
    ('[{file = "TABLE", variants = ["base"]}, {file = "TABLE", variants = ["base"]}]',
     r"compare: runs base_s1, base_s2 come from two of its files"),
])
def test_a_bad_compare_is_refused_naming_the_problem(tmp_path, compare, message):
    with pytest.raises(sweep.SweepError, match=message):
        sweep.load_sweep(compare_study(tmp_path, compare), str(tmp_path))


def test_compare_joins_one_variants_runs_from_two_reports(tmp_path):
    """A peer's seeds 1-2 from one report and seed 3 from another make one arm, in that order."""
    later = write(tmp_path, "later_heldout.csv", COMPARED.splitlines()[0] + "\n"
                  "peer,peer_s3,0.2,0.3,0.4,70000,1.0\n")
    spec = compare_study(tmp_path, '[{file = "TABLE", variants = ["base", "peer"]}, '
                                   f'{{file = "{later}", variants = ["peer"]}}]')
    text = pathlib.Path(spec).read_text().replace("seeds = [1, 2]", "seeds = [1, 2, 3]")
    pathlib.Path(spec).write_text(text)
    loaded = sweep.load_sweep(spec, str(tmp_path))
    assert list(loaded.compared) == ["base", "peer"]
    assert [run["run"] for run in loaded.compared["peer"]] == ["peer_s1", "peer_s3"]
    assert loaded.compared["peer"][1]["laps_last"] == 0.4


def test_compare_refuses_a_variant_without_the_studys_seeds(tmp_path):
    spec = compare_study(tmp_path, '{file = "TABLE", variants = ["base"]}')
    text = pathlib.Path(spec).read_text().replace("seeds = [1, 2]", "seeds = [4, 5]")
    pathlib.Path(spec).write_text(text)
    with pytest.raises(sweep.SweepError, match=r"variant 'base' has no run of seeds \[4, 5\]"):
        sweep.load_sweep(spec, str(tmp_path))
