"""dqn_racer.py end to end: a short run's files, exact --resume (also after Ctrl-C), --eval with
--json and --gif, bad input, and a tiny learning test with known Q-values."""
import copy
import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import trainer_plumbing as plumbing
import torch
from PIL import Image

# A small, fast setting: 36x36 frames (the smallest the Nature CNN takes), the short "easy" track.
SMALL = ["--track", "easy", "--obs-size", "36", "--replay-size", "500", "--learning-starts", "100",
         "--eps-decay-steps", "200", "--target-period", "10", "--max-episode-steps", "60",
         "--eval-every", "100", "--episodes", "2", "--eval-laps", "1", "--threads", "1"]


def metrics_rows(run_dir):
    """metrics.csv rows without the wall-clock column (steps/s differs between runs)."""
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in row.items() if k != "steps_per_second"} for row in rows]


def same_weights(dqn, path_a, path_b):
    a, _ = plumbing.load_weights(str(path_a))
    b, _ = plumbing.load_weights(str(path_b))
    return a.keys() == b.keys() and all(torch.equal(a[key], b[key]) for key in a)


def train(dqn, tmp_path, name, *flags):
    return dqn.main([*SMALL, "--runs-dir", str(tmp_path), "--run-name", name, *flags])


@pytest.fixture(scope="module")
def smoke_run(dqn, tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("runs")
    summary = train(dqn, tmp_path, "smoke", "--total-steps", "300", "--checkpoint-every", "150")
    return tmp_path, summary


def test_run_writes_config_metrics_and_checkpoints(dqn, smoke_run):
    tmp_path, summary = smoke_run
    run_dir = tmp_path / "smoke"
    assert summary["step"] == 300 and summary["updates"] == (300 - 100) // 4
    config = json.loads((run_dir / "config.json").read_text())
    assert config["track"] == "easy" and config["obs_size"] == 36 and config["run_name"] == "smoke"
    for name in ("step_150.pt", "step_300.pt", "last.pt", "best.pt", "resume.pt"):
        assert (run_dir / name).is_file(), f"a run must write {name}"
    rows = metrics_rows(run_dir)
    assert rows, "metrics.csv must hold one row per finished episode"
    header = list(csv.reader(open(run_dir / "metrics.csv")))[0]
    assert header == list(plumbing.METRICS)
    steps = [int(row["step"]) for row in rows]
    assert steps == sorted(steps) and steps[-1] <= 300
    learning = [row for row in rows if row["loss"] != ""]
    assert learning and all(np.isfinite(float(row["mean_q"])) for row in learning)
    assert float(rows[-1]["epsilon"]) == pytest.approx(dqn.Args().eps_end), (
        "epsilon ends at --eps-end")
    written = json.loads((run_dir / "summary.json").read_text())
    assert written["step"] == 300 and written["wall_seconds"] > 0
    assert written["peak_rss_mb"] is None or written["peak_rss_mb"] > 50, (
        "summary.json reports the peak memory in MiB (torch alone needs more than 50)")
    weights, saved = plumbing.load_weights(str(run_dir / "last.pt"))
    assert saved["obs_size"] == 36 and saved["history"] == 1 and saved["action_set"] == "3"


def test_resume_continues_exactly(dqn, tmp_path, smoke_run):
    """Stopped at step 150 and resumed, a run writes the same metrics as the uninterrupted one."""
    smoke_dir = smoke_run[0] / "smoke"
    first = train(dqn, tmp_path, "split", "--total-steps", "150", "--checkpoint-every", "150")
    assert first["step"] == 150
    resumed = dqn.main(["--resume", str(tmp_path / "split"), "--total-steps", "300"])
    assert resumed["step"] == 300 and resumed["updates"] == (300 - 100) // 4, (
        "--resume must continue from the saved step and update counters")
    assert metrics_rows(tmp_path / "split") == metrics_rows(smoke_dir), (
        "a resumed run must reproduce the uninterrupted run exactly (same seed, CPU)")
    assert same_weights(dqn, tmp_path / "split" / "last.pt", smoke_dir / "last.pt"), (
        "the final weights must be identical")
    assert evaluation_rows(tmp_path / "split") == evaluation_rows(smoke_dir), (
        "the evaluations during training, and so best.pt, must survive a resume unchanged")


def test_a_run_from_before_the_added_settings_resumes_as_it_trained(dqn, tmp_path):
    """A config.json written before Args had target_tau, adam_eps, n_step...: the run resumes
    with the values it trained with (hard target copies, torch's Adam eps, one-step targets,
    where today's defaults differ) and ends as the same run uninterrupted."""
    defaults = dqn.Args()
    then = [text for key, value in plumbing.ADDED_SETTINGS.items()
            if getattr(defaults, key) != value
            for text in (f"--{key.replace('_', '-')}", str(value))]
    assert "--n-step" in then, "n = 3 is the default now; the runs before it had n = 1"
    train(dqn, tmp_path, "whole", *then, "--total-steps", "300", "--checkpoint-every", "150")
    train(dqn, tmp_path, "old", *then, "--total-steps", "150", "--checkpoint-every", "150")
    config_path = tmp_path / "old" / "config.json"
    config = json.loads(config_path.read_text())
    for key in plumbing.ADDED_SETTINGS:
        del config[key]
    config_path.write_text(json.dumps(config))
    dqn.main(["--resume", str(tmp_path / "old"), "--total-steps", "300"])
    assert metrics_rows(tmp_path / "old") == metrics_rows(tmp_path / "whole")
    assert same_weights(dqn, tmp_path / "old" / "last.pt", tmp_path / "whole" / "last.pt")


def test_polyak_tau_1_is_a_copy_after_every_update(dqn, tmp_path):
    """Q^ <- 1 Q + 0 Q^ after each update is the hard copy with C = 1: the same run, bit for bit;
    a small tau is another run."""
    copies = train(dqn, tmp_path, "copies", "--total-steps", "300", "--target-period", "1")
    polyak = train(dqn, tmp_path, "polyak", "--total-steps", "300", "--target-tau", "1")
    assert copies["updates"] == polyak["updates"] == 50
    assert metrics_rows(tmp_path / "copies") == metrics_rows(tmp_path / "polyak")
    assert same_weights(dqn, tmp_path / "copies" / "last.pt", tmp_path / "polyak" / "last.pt")
    train(dqn, tmp_path, "slow", "--total-steps", "300", "--target-tau", "0.01")
    assert not same_weights(dqn, tmp_path / "copies" / "last.pt", tmp_path / "slow" / "last.pt")


def test_mixed_starts_alternate_and_resume_exactly(dqn, tmp_path):
    """--train-start mixed: resumed mid-episode, the env replays that episode from the start the
    episode had (here a random one), so the run is the same as an uninterrupted one."""
    whole = train(dqn, tmp_path, "whole", "--total-steps", "300", "--train-start", "mixed")
    train(dqn, tmp_path, "split", "--total-steps", "170", "--checkpoint-every", "170",
          "--train-start", "mixed")
    episode_at_split = len(metrics_rows(tmp_path / "split"))
    assert dqn.training_start_position("mixed", episode_at_split) == "random", (
        "the test must stop the run inside an episode that began at a random segment")
    resumed = dqn.main(["--resume", str(tmp_path / "split"), "--total-steps", "300"])
    assert resumed["step"] == whole["step"] == 300
    assert metrics_rows(tmp_path / "split") == metrics_rows(tmp_path / "whole")
    assert same_weights(dqn, tmp_path / "split" / "last.pt", tmp_path / "whole" / "last.pt")


def evaluation_rows(run_dir):
    with open(os.path.join(run_dir, "evaluations.csv"), newline="") as f:
        return list(csv.DictReader(f))


def test_best_pt_holds_the_weights_that_drove_furthest(dqn, smoke_run):
    """evaluations.csv has a greedy evaluation every --eval-every steps once learning runs, the
    paper's test beside the diverse one, and best.pt is the first of those that drove furthest
    from diverse starts: evaluated again it drives the same."""
    tmp_path, _ = smoke_run
    run_dir = tmp_path / "smoke"
    rows = evaluation_rows(run_dir)
    assert [int(row["step"]) for row in rows] == [200, 300], (
        "learning starts after step 100: evaluations at steps 200 and 300 (--eval-every 100)")
    assert list(rows[0]) == list(plumbing.EVALUATIONS)
    scores = [float(row["diverse_laps_driven"]) for row in rows]
    weights, saved = plumbing.load_weights(str(run_dir / "best.pt"))
    assert saved["step"] == int(rows[scores.index(max(scores))]["step"])
    args = dqn.Args(**saved["args"])
    q_net = dqn.make_network(plumbing.network_config(args), torch.device("cpu"))
    q_net.load_state_dict(weights)
    again = dqn.greedy_evaluation(q_net, args, torch.device("cpu"))
    assert again["diverse"]["laps_driven"] == pytest.approx(max(scores))
    assert again["line"]["distance"] > 0 and again["line"]["episodes"] == 2


def test_diverse_starts_differ_and_repeat(dqn):
    """The diverse evaluation starts at other places, offsets and speeds in each episode, the
    same ones for the same seed; the paper's test starts every episode at the line."""
    starts = [plumbing.evaluation_start("diverse", seed) for seed in range(100, 110)]
    assert starts == [plumbing.evaluation_start("diverse", seed) for seed in range(100, 110)]
    assert len({s["start_position"] for s in starts}) == 10
    assert all(abs(s["start_x"]) <= 0.5 and 0 <= s["start_speed"] <= 0.6 for s in starts)
    assert plumbing.evaluation_start("line", 100) == {}
    args = dqn.Args(track="easy", obs_size=36, episodes=3, eval_laps=1, eval_starts="diverse")
    summary = dqn.drive_episodes(args, lambda state, env: (2, None), "straight", quiet=True)
    assert len({e["distance"] for e in summary["episodes"]}) == 3


def test_evaluations_during_training_leave_the_run_unchanged(dqn, tmp_path, smoke_run):
    """The greedy evaluations use their own env and seeds: without them (one at the very end)
    the run's episodes and weights are the same."""
    train(dqn, tmp_path, "quiet", "--total-steps", "300", "--checkpoint-every", "150",
          "--eval-every", "300")
    assert metrics_rows(tmp_path / "quiet") == metrics_rows(smoke_run[0] / "smoke")
    assert same_weights(dqn, tmp_path / "quiet" / "last.pt", smoke_run[0] / "smoke" / "last.pt")
    assert [int(row["step"]) for row in evaluation_rows(tmp_path / "quiet")] == [300]


def test_ctrl_c_saves_and_resume_matches_uninterrupted_prioritized_run(dqn, tmp_path):
    flags = [*SMALL, "--prioritized", "--per-sort-every", "100", "--total-steps", "1000",
             "--checkpoint-every", "100000", "--runs-dir", str(tmp_path)]
    reference = dqn.main([*flags, "--run-name", "whole"])
    script = dqn.__file__
    process = subprocess.Popen([sys.executable, script, *flags, "--run-name", "stopped"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    metrics = tmp_path / "stopped" / "metrics.csv"
    deadline = time.time() + 300
    while not (metrics.is_file() and len(metrics.read_text().splitlines()) > 3):
        if process.poll() is not None:
            break
        if time.time() > deadline:  # Ctrl-C before the loop (during imports) is not tested
            process.kill()
            pytest.skip("the run did not reach its training loop within 300 s (machine busy)")
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=300)
    if process.returncode == 0 and "interrupted" not in output:
        pytest.skip("the run finished before Ctrl-C arrived (machine too fast for this test)")
    assert process.returncode == 130, f"Ctrl-C must save and exit with 130; output:\n{output}"
    assert (tmp_path / "stopped" / "resume.pt").is_file()
    resumed = dqn.main(["--resume", str(tmp_path / "stopped")])
    assert resumed["step"] == reference["step"] == 1000
    assert metrics_rows(tmp_path / "stopped") == metrics_rows(tmp_path / "whole"), (
        "after Ctrl-C and --resume the metrics must equal those of an uninterrupted run")


@pytest.mark.parametrize("flags", [
    ["--obs-mode", "gray", "--history", "4", "--prioritized", "--no-double", "--double-bug",
     "--loss", "paper", "--optimizer", "adagrad", "--max-grad-norm", "10"],
    ["--action-set", "9", "--no-double", "--optimizer", "adam", "--reward", "R1", "--track", "v4",
     "--traffic", "20", "--sprites"],
])
def test_other_options_train_and_resume(dqn, tmp_path, flags):
    """The paper's other options run through the same loop, checkpoint and resume."""
    summary = train(dqn, tmp_path, "options", "--total-steps", "160", "--checkpoint-every", "80",
                    *flags)
    assert summary["updates"] == (160 - 100) // 4
    _, saved = plumbing.load_weights(str(tmp_path / "options" / "last.pt"))
    given = dict(zip(flags[::2], flags[1::2]))
    assert saved["history"] == int(given.get("--history", 1))
    assert saved["action_set"] == given.get("--action-set", "3")
    resumed = dqn.main(["--resume", str(tmp_path / "options"), "--total-steps", "200"])
    assert resumed["step"] == 200


def test_drive_episodes_names_what_ended_each_episode(dqn):
    """A driver that always steers left leaves the road in every episode: each crash is
    "off_road", and the totals count them per lap driven."""
    args = dqn.Args(track="easy", obs_size=36, episodes=3, eval_laps=1, random_start_steps=0)
    left = dqn.make_env(args).unwrapped.action_names.index("left+faster")
    summary = dqn.drive_episodes(args, lambda state, env: (left, None), "always left",
                                 quiet=True)
    assert [e["crash"] for e in summary["episodes"]] == ["off_road"] * 3
    total = summary["total"]
    assert total["off_road"] == total["crashes"] == 3
    assert total["car_collisions"] == total["sprite_collisions"] == 0
    assert total["crashes_per_lap"] == pytest.approx(3 / total["laps_driven"])
    assert total["car_collisions_per_lap"] == 0


def test_eval_json_and_gif(dqn, smoke_run, tmp_path, capsys):
    checkpoint = str(smoke_run[0] / "smoke" / "best.pt")
    json_path, gif_path = tmp_path / "summary.json", tmp_path / "drive.gif"
    summary = dqn.main(["--eval", checkpoint, "--episodes", "2", "--seed", "3", "--track", "easy",
                        "--eval-laps", "1", "--random-start-steps", "3", "--json", str(json_path),
                        "--gif", str(gif_path), "--gif-steps", "20", "--threads", "1"])
    printed = capsys.readouterr().out
    assert "episode 0:" in printed and "total:" in printed
    saved = json.loads(json_path.read_text())
    assert saved == json.loads(json.dumps(summary))
    assert len(saved["episodes"]) == 2
    for episode in saved["episodes"]:
        assert {"turns_completed", "laps", "crashed", "crash", "distance", "mean_speed"} <= set(
            episode)
        assert episode["crashed"] == (episode["crash"] is not None)
        assert episode["crashed"] or episode["laps"] == 1, (
            "an evaluation episode ends at a crash or after --eval-laps laps")
    for key in ("turns_completed", "laps", "episodes_with_a_lap", "crashes", "crashes_per_lap",
                "distance", "mean_speed"):
        assert key in saved["total"], f"the JSON total must report {key}"
    total = saved["total"]
    assert total["episodes_with_a_lap"] == sum(e["laps"] >= 1 for e in saved["episodes"])
    lap_length = 375 * 200  # the easy track: 375 segments of 200 units
    assert total["crashes_per_lap"] == pytest.approx(
        total["crashes"] / (total["distance"] / lap_length))
    gif = Image.open(gif_path)
    assert gif.n_frames == min(20, saved["episodes"][0]["steps"]) and gif.size == (480, 360)


def test_eval_drives_on_the_track_the_checkpoint_trained_on(dqn, smoke_run):
    """Without --track, --eval uses the run's own world (here "easy"); a flag overrides it."""
    checkpoint = str(smoke_run[0] / "smoke" / "last.pt")
    common = ["--eval", checkpoint, "--episodes", "1", "--eval-laps", "1", "--threads", "1"]
    assert dqn.main(common)["track"] == "easy"
    assert dqn.main([*common, "--track", "straight"])["track"] == "straight"


def test_eval_loads_a_weights_only_checkpoint(dqn, tmp_path):
    """A shipped file holds only the weights and a small config (here: gray, history 4)."""
    config = {"action_set": "3", "obs_mode": "gray", "obs_size": 36, "history": 4}
    net = dqn.make_network(config, torch.device("cpu"))
    path = tmp_path / "racer.pt"
    plumbing.save_verified(str(path), "checkpoint", {"model": net.state_dict(), "config": config})
    summary = dqn.main(["--eval", str(path), "--episodes", "1", "--track", "easy",
                        "--eval-laps", "1", "--threads", "1"])
    assert summary["config"] == {**config, "dueling": False}, (
        "eval must build the network the checkpoint was made for (one without 'dueling' has the "
        "plain head)")


def test_old_format_checkpoint_is_refused_and_can_be_upgraded(dqn, capsys, tmp_path):
    """A weights file of format 1 (no version, no checksum) is refused with the command that
    converts it; the converted file evaluates."""
    config = {"action_set": "3", "obs_mode": "rgb", "obs_size": 36, "history": 1}
    old, new = tmp_path / "old.pt", tmp_path / "new.pt"
    torch.save({"model": dqn.make_network(config, torch.device("cpu")).state_dict(),
                "config": config}, old)
    code, err = run_main(dqn, capsys, ["--eval", str(old)])
    assert code == 2 and "format version" in err and "upgrade" in err
    plumbing.main(["upgrade", str(old), str(new)])
    summary = dqn.main(["--eval", str(new), "--episodes", "1", "--track", "easy",
                        "--eval-laps", "1", "--threads", "1"])
    assert summary["config"] == {**config, "dueling": False}


def run_main(dqn, capsys, argv):
    with pytest.raises(SystemExit) as exit_info:
        dqn.main(argv)
    return exit_info.value.code, capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--reward", "R7"], "R7"),
    (["--action-set", "5"], "action-set"),
    (["--obs-mode", "hsv"], "obs-mode"),
    (["--optimizer", "sgd"], "optimizer"),
    (["--loss", "mse"], "loss"),
    (["--device", "tpu"], "device"),
    (["--track", "v9"], "track"),
    (["--train-start", "middle"], "train-start"),
    (["--track-seed", "-1"], "--track-seed must be >= 0"),
    (["--history", "2"], "history"),
    (["--replay-size", "0"], "--replay-size must be > 0"),
    (["--batch-size", "-3"], "--batch-size must be > 0"),
    (["--total-steps", "0"], "--total-steps must be > 0"),
    (["--learning-rate", "nan"], "--learning-rate must be a finite number"),
    (["--learning-rate", "inf"], "--learning-rate must be a finite number"),
    (["--max-grad-norm", "nan"], "--max-grad-norm"),
    (["--rms-momentum", "1.5"], "--rms-momentum must be in [0, 1]"),
    (["--rms-eps", "-0.1"], "--rms-eps must be >= 0"),
    (["--obs-size", "20"], "--obs-size"),
    (["--learning-starts", "10"], "--learning-starts"),
    (["--double", "--double-bug"], "--double-bug"),
    (["--eval", "no/such/checkpoint.pt"], "does not exist"),
    (["--eval", "tests"], "is a folder, not a file"),
    (["--resume", "no/such/run"], "config.json is missing"),
])
def test_bad_input_exits_with_code_2_and_names_the_problem(dqn, capsys, argv, message):
    code, err = run_main(dqn, capsys, argv)
    assert code == 2, f"bad input {argv} must exit with code 2 like argparse"
    assert message in err, f"the error message for {argv} should mention {message!r}: {err}"
    assert "Traceback" not in err


@pytest.mark.parametrize("argv, message", [
    (["--run-name", "a" * 300], "--run-name must be a plain folder name of at most 255"),
    (["--runs-dir", ""], "--runs-dir '' is not a folder"),
    (["--replay-size", "1", "--batch-size", "1", "--learning-starts", "1"],
     "--replay-size must be >= 3"),
])
def test_bad_run_settings_exit_2_before_the_run_writes_anything(dqn, capsys, tmp_path,
                                                                monkeypatch, argv, message):
    """A 300-character name, an empty --runs-dir (it wrote into the current folder), a replay
    too small to hold one transition."""
    monkeypatch.chdir(tmp_path)
    code, err = run_main(dqn, capsys, [*SMALL, "--total-steps", "120", "--runs-dir",
                                       str(tmp_path / "runs"), *argv])
    assert code == 2 and message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1
    assert os.listdir(tmp_path) == [], "nothing may be written"


def test_threads_beyond_the_cores_are_capped_at_the_cores():
    """--threads 1000 on a 2-core machine crawled (load 159, nothing finished): torch gets one
    thread per core at most; 0 still means one per core."""
    cores = os.cpu_count()
    try:
        for threads, expected in ((1000, cores), (0, cores), (1, 1)):
            plumbing.seed_everything(1, torch.device("cpu"), threads)
            assert torch.get_num_threads() == expected, f"--threads {threads}"
    finally:
        torch.set_num_threads(1)


@pytest.mark.parametrize("flag, name, message", [
    ("--json", "folder", "is a folder"),
    ("--gif", "folder", "is a folder"),
    ("--gif", "drive.png", "must end in .gif"),
    ("--gif", "drive", "must end in .gif"),
])
def test_bad_eval_outputs_exit_2_before_the_evaluation(dqn, capsys, smoke_run, tmp_path, flag,
                                                       name, message):
    (tmp_path / "folder").mkdir()
    with pytest.raises(SystemExit) as exit_info:
        dqn.main(["--eval", str(smoke_run[0] / "smoke" / "best.pt"), "--episodes", "1",
                  "--eval-laps", "1", "--threads", "1", flag, str(tmp_path / name),
                  "--gif-steps", "3"])
    out, err = capsys.readouterr()
    assert exit_info.value.code == 2 and message in err and "Traceback" not in err, err
    assert "episode 0" not in out, "checked before the evaluation, not after"
    assert os.listdir(tmp_path) == ["folder"]


def test_eval_writes_through_symlinks_and_keeps_them(dqn, smoke_run, tmp_path):
    """--json and --gif naming symlinks: the links stay links, their targets get the files."""
    for name in ("summary.json", "drive.gif"):
        (tmp_path / name).write_bytes(b"old")
        (tmp_path / f"link_{name}").symlink_to(tmp_path / name)
    dqn.main(["--eval", str(smoke_run[0] / "smoke" / "best.pt"), "--episodes", "1",
              "--eval-laps", "1", "--threads", "1", "--json", str(tmp_path / "link_summary.json"),
              "--gif", str(tmp_path / "link_drive.gif"), "--gif-steps", "3"])
    for name in ("summary.json", "drive.gif"):
        assert (tmp_path / f"link_{name}").is_symlink(), f"--{name} replaced the link by a file"
    assert json.loads((tmp_path / "summary.json").read_text())["total"]["episodes"] == 1
    assert Image.open(tmp_path / "drive.gif").n_frames == 3


def test_summary_counts_the_bytes_of_the_runs_evaluations(smoke_run):
    """experiments/sweep.py reads a finished run's evaluations.csv up to these bytes: a row
    added later is not the run's."""
    run_dir = smoke_run[0] / "smoke"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["evaluations_bytes"] == (run_dir / "evaluations.csv").stat().st_size


@pytest.mark.parametrize("field, value", [("train_start", "middle"), ("optimizer", "sgd"),
                                          ("track", "v9")])
def test_validate_checks_choices_of_args_built_in_code(dqn, field, value):
    """Args(...) built in a notebook skips argparse: validate() must still name the bad value."""
    with pytest.raises(ValueError, match=f"--{field.replace('_', '-')} '{value}'"):
        plumbing.validate(dqn.Args(**{field: value}))


def test_incompatible_checkpoint_is_refused(dqn, capsys, smoke_run):
    checkpoint = str(smoke_run[0] / "smoke" / "last.pt")
    code, err = run_main(dqn, capsys, ["--eval", checkpoint, "--obs-mode", "gray"])
    assert code == 2 and "obs-mode" in err and "rgb" in err, (
        "a checkpoint trained on rgb frames must be refused with --obs-mode gray, naming both")
    code, err = run_main(dqn, capsys, ["--eval", checkpoint, "--action-set", "9"])
    assert code == 2 and "action-set" in err


def test_resume_refuses_changed_settings(dqn, capsys, smoke_run):
    code, err = run_main(dqn, capsys, ["--resume", str(smoke_run[0] / "smoke"), "--gamma", "0.5"])
    assert code == 2 and "gamma" in err


def test_resume_refuses_a_run_of_another_version(dqn, capsys, smoke_run, tmp_path):
    """A config.json with a setting this version does not have (here an older one's) is refused
    by name, not with a TypeError."""
    old = tmp_path / "old"
    old.mkdir()
    (old / "resume.pt").write_bytes(b"")
    config = json.loads((smoke_run[0] / "smoke" / "config.json").read_text())
    config["best_window"] = config.pop("eval_every")
    (old / "config.json").write_text(json.dumps(config))
    code, err = run_main(dqn, capsys, ["--resume", str(old)])
    assert code == 2 and "best_window" in err and "eval_every" in err and "version" in err


def test_unreadable_checkpoint_is_refused(dqn, capsys, tmp_path):
    path = tmp_path / "broken.pt"
    path.write_bytes(b"not a checkpoint")
    code, err = run_main(dqn, capsys, ["--eval", str(path)])
    assert code == 2 and "cannot be read" in err


# --- learning: Q-values of a tiny corridor MDP converge to the known values -------------------

GAMMA = 0.9


def corridor_frame(cell):
    """36x36 gray frame with a bright band at the cell (cells 0..4; 0 and 4 end the episode)."""
    frame = np.zeros((36, 36, 1), dtype=np.uint8)
    frame[:, cell * 7:cell * 7 + 7] = 255
    return frame


def corridor_step(cell, action):
    """Actions 0 left, 1 right, 2 stay. Reaching cell 4 pays +1, cell 0 pays -1; both end."""
    cell += (-1, 1, 0)[action]
    return cell, {4: 1.0, 0: -1.0}.get(cell, 0.0), cell in (0, 4)


# Q*(cell, action) with gamma 0.9 for cells 1, 2, 3: V*(3) = 1, V*(2) = 0.9, V*(1) = 0.81.
CORRIDOR_Q = np.array([[-1.0, 0.81, 0.729],
                       [0.729, 0.9, 0.81],
                       [0.81, 1.0, 0.9]])


@pytest.mark.parametrize("double", [True, False])
def test_q_learning_converges_on_a_tiny_corridor(dqn, double):
    """Random behaviour, the script's replay and learn(): Q must reach the true values.

    A sign error in the TD error, a wrong action index, a target without (1 - terminated) or
    a bootstrap from the wrong state all make this fail.
    """
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    args = dqn.Args(gamma=GAMMA, optimizer="adam", learning_rate=5e-4, double=double)
    device = torch.device("cpu")
    q_net = dqn.make_network({"obs_mode": "gray", "history": 1, "action_set": "3",
                              "obs_size": 36}, device)
    target_net = copy.deepcopy(q_net)
    optimizer = dqn.make_optimizer(args, q_net.parameters())
    replay = dqn.UniformReplay(2000, (36, 36, 1), 1, seed=0)
    cell, updates = None, 0
    for step in range(1300):
        if cell is None:
            cell = int(rng.integers(1, 4))
            replay.add(corridor_frame(cell), 0, 0.0, False, episode_start=True)
        action = int(rng.integers(3))
        cell, reward, terminated = corridor_step(cell, action)
        replay.add(corridor_frame(cell), action, reward, terminated, episode_start=False)
        cell = None if terminated else cell
        if step >= 200:
            dqn.learn(q_net, target_net, optimizer, replay.sample(32), args, device)
            updates += 1
            if updates % 100 == 0:
                target_net.load_state_dict(q_net.state_dict())
    with torch.no_grad():
        q = q_net(torch.from_numpy(np.stack([corridor_frame(c) for c in (1, 2, 3)]))).numpy()
    assert np.abs(q - CORRIDOR_Q).max() < 0.1, (
        f"after 1,100 updates Q should be close to the true values\n{CORRIDOR_Q}\ngot\n"
        f"{q.round(3)}")
    assert list(q.argmax(axis=1)) == [1, 1, 1], "the greedy policy must drive right"


# --- learning on the real env: the "easy" track from 36x36 pixels in 2,500 steps --------------


def random_policy_distance(dqn, episodes, seed, random_start_steps, laps):
    """Mean distance of uniformly random driving under the evaluation's starts and limits."""
    args = dqn.Args(track="easy", obs_size=36)
    env = dqn.make_env(args, max_laps=laps)
    rng = np.random.default_rng(seed)
    distances = []
    for episode in range(episodes):
        env.reset(seed=seed + episode, options={"random_start_steps": random_start_steps})
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, info = env.step(int(rng.integers(3)))
        distances.append(info["distance"])
    return float(np.mean(distances))


def test_training_loop_learns_to_drive_the_easy_track(dqn, tmp_path):
    """The whole loop (acting, replay, targets, updates): greedy driving must go much further than
    random driving. A wrong action stored, a flipped TD error or a broken target fails this."""
    train(dqn, tmp_path, "learn", "--total-steps", "2500", "--learning-starts", "500",
          "--replay-size", "2500", "--eps-decay-steps", "1500", "--target-period", "100",
          "--train-frequency", "2", "--optimizer", "adam", "--learning-rate", "5e-4",
          "--max-episode-steps", "300", "--seed", "2", "--threads", "2", "--train-start", "line",
          "--eval-every", "2500")
    summary = dqn.main(["--eval", str(tmp_path / "learn" / "last.pt"), "--episodes", "5",
                        "--track", "easy", "--eval-laps", "3", "--seed", "1", "--threads", "2"])
    greedy = summary["total"]["distance"] / 5
    random = random_policy_distance(dqn, 5, seed=1, random_start_steps=10, laps=3)
    assert greedy > 3 * random, (
        f"after 2,500 steps the greedy policy should drive much further than random driving: "
        f"{greedy:.0f} vs {random:.0f} world units per episode")
