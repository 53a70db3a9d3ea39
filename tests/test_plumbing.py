"""trainer_plumbing on its own: checksums, atomic writes, append-only CSV logs, and a short run
of the restructured trainer against the metrics the single-file trainer wrote before."""
import csv
import dataclasses
import json
import os
import pathlib
import stat
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

import trainer_plumbing as plumbing

DATA = pathlib.Path(__file__).parent / "data" / "before_restructure"
# the settings of the runs in tests/data/before_restructure, written by dqn_racer.py at 96076a7
BEFORE = ["--track", "easy", "--obs-size", "36", "--replay-size", "800", "--learning-starts",
          "200", "--eps-decay-steps", "600", "--target-period", "10", "--max-episode-steps", "80",
          "--eval-every", "300", "--episodes", "2", "--eval-laps", "1", "--threads", "1",
          "--total-steps", "1200", "--checkpoint-every", "600", "--n-step", "1"]  # one-step then


def read_rows(path, leave_out=("steps_per_second",)):
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k not in leave_out} for row in csv.DictReader(f)]


@pytest.mark.parametrize("name, flags", [("uniform", []),
                                         ("per", ["--prioritized", "--history", "4",
                                                  "--obs-mode", "gray"])])
def test_a_short_run_writes_what_the_single_file_trainer_wrote(dqn, tmp_path, name, flags):
    """Same seed and settings as before the restructure: the same metrics.csv and evaluations.csv.
    Before learning starts nothing depends on torch's kernels, so those rows must match on any
    CPU; after it, another CPU's float rounding may change a greedy action (results/README.md),
    so the whole file is compared only where the first learning row agrees."""
    dqn.main([*BEFORE, *flags, "--runs-dir", str(tmp_path), "--run-name", name])
    # `laps` left out: for an episode that starts off the line the env now counts whole lap
    # lengths driven, where it counted crossings of the start line (sim/env.py, Version History)
    leave_out = ("steps_per_second", "laps")
    before = read_rows(DATA / name / "metrics.csv", leave_out)
    after = read_rows(tmp_path / name / "metrics.csv", leave_out)
    warm_up = [row for row in before if row["loss"] == ""]
    assert warm_up and after[:len(warm_up)] == warm_up, "the random warm-up must be identical"
    first = len(warm_up)
    if after[first]["mean_q"] != before[first]["mean_q"]:
        pytest.skip("this CPU rounds torch's kernels differently: only the warm-up is comparable")
    # the same episodes; mean Q and loss within rounding (CPUs differ in the last digits, and
    # the differences grow with the updates)
    rounded = ("mean_q", "loss")
    assert [{k: v for k, v in row.items() if k not in rounded} for row in after] == [
        {k: v for k, v in row.items() if k not in rounded} for row in before]
    for row_after, row_before in zip(after, before):
        for key in rounded:
            assert float(row_after[key] or 0) == pytest.approx(float(row_before[key] or 0),
                                                               rel=2e-3, abs=1e-6), row_after
    # the paper's test, as before; the diverse evaluation's columns are new
    new = read_rows(tmp_path / name / "evaluations.csv")
    assert [{k: row[k] for k in plumbing.EVALUATIONS[:7]} for row in new] == read_rows(
        DATA / name / "evaluations.csv")


def test_checksum_sees_one_flipped_bit_in_any_part():
    content = {"model": {"w": torch.arange(6.0)}, "step": 3, "names": ["a", "b"],
               "rng": {"state": 2**100}}
    reference = plumbing.checksum(content)
    assert plumbing.checksum({**content}) == reference
    flipped = content["model"]["w"].clone()
    flipped.view(torch.int32)[2] ^= 1
    assert plumbing.checksum({**content, "model": {"w": flipped}}) != reference
    assert plumbing.checksum({**content, "step": 4}) != reference
    assert plumbing.checksum({**content, "rng": {"state": 2**100 + 1}}) != reference
    assert plumbing.checksum({**content, "names": ["b", "a"]}) != reference


def test_atomic_write_keeps_the_old_file_and_no_temporary_one_after_a_failure(tmp_path):
    path = tmp_path / "file"
    plumbing.atomic_write(path, lambda f: f.write(b"old"))

    def fail(f):
        f.write(b"half")
        raise OSError("No space left on device")

    with pytest.raises(OSError):
        plumbing.atomic_write(path, fail)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["file"]


def test_atomic_write_writes_through_a_symlink_and_keeps_it(tmp_path):
    """A symlink is written through: the link stays a link, its target gets the content."""
    target, link = tmp_path / "target.json", tmp_path / "link.json"
    target.write_bytes(b"old")
    link.symlink_to(target)
    plumbing.atomic_write(str(link), lambda f: f.write(b"new"))
    assert link.is_symlink() and target.read_bytes() == b"new"


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes here")
def test_atomic_write_writes_into_a_pipe_as_it_is(tmp_path):
    """A pipe (like a device or /dev/stdout) is written to, not replaced by a regular file."""
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # a reader, so the writer's open returns
    try:
        plumbing.atomic_write(str(fifo), lambda f: f.write(b"summary"))
        assert stat.S_ISFIFO(os.lstat(fifo).st_mode), "the pipe must stay a pipe"
        assert os.read(reader, 100) == b"summary"
    finally:
        os.close(reader)
    assert os.listdir(tmp_path) == ["pipe"]


def test_save_verified_round_trips_and_names_the_kind(tmp_path):
    path = str(tmp_path / "x.pt")
    plumbing.save_verified(path, "checkpoint", {"a": torch.ones(2), "n": 5})
    assert plumbing.read_verified(path, "checkpoint")["n"] == 5
    with pytest.raises(ValueError, match="resume file .* is format 2 'checkpoint'"):
        plumbing.read_verified(path, "resume file")
    open(path, "wb").close()
    with pytest.raises(ValueError, match="is empty"):
        plumbing.read_verified(path, "checkpoint")


def test_csv_log_is_cut_back_to_the_saved_rows_and_refuses_lost_ones(tmp_path):
    path = str(tmp_path / "log.csv")
    log = plumbing.CsvLog(path, ("step", "x"))
    log.write([1, "a"])
    saved = log.position()
    log.write([2, "b"])  # written after the save: a kill here, then a resume
    log.close()
    resumed = plumbing.CsvLog(path, ("step", "x"), saved)
    resumed.write([2, "b"])
    resumed.close()
    assert open(path).read().splitlines() == ["step,x", "1,a", "2,b"]
    with open(path, "w") as f:
        f.write("step,x\n")  # a file emptied by the old trainer's rewrite
    with pytest.raises(ValueError, match="lost or changed rows"):
        plumbing.CsvLog(path, ("step", "x"), saved)


def test_frames_round_trip_and_truncation_is_refused(tmp_path):
    frames = np.random.default_rng(0).integers(0, 256, (50, 8, 8, 3), dtype=np.uint8)
    path = str(tmp_path / "frames.npy")
    sha = plumbing.write_frames(path, frames)
    assert np.array_equal(np.load(path, allow_pickle=False), frames), "a plain .npy file"
    out = np.zeros_like(frames)
    plumbing.read_frames_into(path, out, sha)
    assert np.array_equal(out, frames)
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) - 10)
    with pytest.raises(ValueError, match="truncated"):
        plumbing.read_frames_into(path, out, sha)


def test_checkpoint_whose_config_does_not_fit_its_weights_is_refused(dqn, tmp_path, capsys):
    net = dqn.make_network({"action_set": "3", "obs_mode": "rgb", "obs_size": 36, "history": 1},
                           torch.device("cpu"))
    path = str(tmp_path / "wrong.pt")
    config = {"action_set": "9", "obs_mode": "rgb", "obs_size": 36, "history": 1}
    plumbing.save_verified(path, "checkpoint", {"model": net.state_dict(), "config": config})
    with pytest.raises(SystemExit) as exit_info:
        dqn.main(["--eval", path])
    assert exit_info.value.code == 2 and "do not fit" in capsys.readouterr().err
    plumbing.save_verified(path, "checkpoint", {"model": net.state_dict(), "config": {
        **config, "action_set": "3", "args": {"track": "v9"}}})
    with pytest.raises(SystemExit):
        dqn.main(["--eval", path])
    err = capsys.readouterr().err
    assert "v9" in err and "checkpoint" in err


def test_ctrl_c_while_torch_loads_is_one_line_and_exit_130(tmp_path):
    """SIGINT in the seconds `import torch` takes when dqn_racer.py starts (sent here by an
    import hook, as torch begins to load): one line and exit 130, not a KeyboardInterrupt
    traceback."""
    probe = tmp_path / "probe.py"
    probe.write_text(textwrap.dedent(f"""
        import builtins, os, signal, sys
        sys.path.insert(0, {str(pathlib.Path(__file__).resolve().parents[1])!r})
        load = builtins.__import__

        def interrupting(name, *args, **kwargs):
            if name == "torch" and "torch" not in sys.modules:
                os.kill(os.getpid(), signal.SIGINT)
            return load(name, *args, **kwargs)

        builtins.__import__ = interrupting
        import dqn_racer
        print("dqn_racer was imported: the SIGINT was lost")
    """))
    done = subprocess.run([sys.executable, str(probe)], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 130, (done.returncode, done.stderr[-2000:])
    assert done.stderr.splitlines() == ["interrupted by SIGINT while starting; nothing was saved"]
    assert done.stdout == ""


def test_config_files_of_earlier_versions_read_as_todays_settings(dqn):
    """A config.json that dqn_racer.py wrote before Args gained its newest fields (this one on
    2026-12-20, before --lr-decay-start): every field it lacks has its ADDED_SETTINGS value, so
    --resume takes it. A field added to Args without an ADDED_SETTINGS entry fails here."""
    path = pathlib.Path(__file__).parent / "data" / "old_configs" / "levers_dueling_s1.json"
    config = plumbing.saved_settings(json.loads(path.read_text()), str(path))
    fields = {f.name for f in dataclasses.fields(dqn.Args)}
    assert set(config) == fields, (
        f"Args fields without a value for older runs (add them to ADDED_SETTINGS): "
        f"{sorted(fields - set(config))}")
    assert config["lr_decay_start"] == 0, "the runs before the flag had a constant rate"
