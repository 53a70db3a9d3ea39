"""Run files that cannot run code, cannot be damaged silently, and survive kills: crafted and
byte-flipped files are refused by name; kill -9 and SIGTERM at random moments, then --resume,
give the same run as an uninterrupted one; a diverging run stops with a message."""
import csv
import os
import pickle
import random
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import trainer_plumbing as plumbing

ROOT = os.path.dirname(os.path.abspath(plumbing.__file__))
TINY = ["--track", "easy", "--obs-size", "36", "--replay-size", "400", "--learning-starts", "60",
        "--eps-decay-steps", "200", "--target-period", "10", "--max-episode-steps", "60",
        "--eval-every", "80", "--episodes", "1", "--eval-laps", "1", "--threads", "1",
        "--checkpoint-every", "40"]


def trainer(*argv):
    return subprocess.run([sys.executable, "dqn_racer.py", *argv], capture_output=True,
                          text=True, timeout=300, cwd=ROOT)


def rows(run_dir, name):
    with open(os.path.join(run_dir, name), newline="") as f:
        return [{k: v for k, v in row.items() if k != "steps_per_second"}
                for row in csv.DictReader(f)]


def weights(path):
    return plumbing.load_weights(str(path))[0]


@pytest.fixture(scope="module")
def finished(dqn, tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    dqn.main([*TINY, "--total-steps", "240", "--runs-dir", str(runs), "--run-name", "whole"])
    return runs / "whole"


class Evil:
    """Unpickling this runs `touch`: what a crafted run file would do with plain pickle."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("name, flag", [("last.pt", "--eval"), ("resume.pt", "--resume")])
def test_a_crafted_file_runs_no_code_and_is_refused_by_name(finished, tmp_path, name, flag):
    run = tmp_path / "run"
    run.mkdir()
    for file in ("config.json", "metrics.csv", "evaluations.csv"):
        (run / file).write_bytes((finished / file).read_bytes())
    marker = tmp_path / "code_ran"
    torch.save({"format": 2, "kind": "x", "content": Evil(marker), "sha256": ""}, run / name)
    result = trainer(flag, str(run / name) if flag == "--eval" else str(run))
    assert not marker.exists(), "loading a run file must never run code"
    assert result.returncode == 2 and name in result.stderr and "Traceback" not in result.stderr


def test_the_old_pickle_resume_file_is_refused(finished, tmp_path):
    run = tmp_path / "old"
    run.mkdir()
    (run / "config.json").write_bytes((finished / "config.json").read_bytes())
    (run / "resume.state").write_bytes(pickle.dumps({"step": 3}))
    result = trainer("--resume", str(run), "--total-steps", "300")
    assert result.returncode == 2 and "resume.state" in result.stderr and "pickle" in result.stderr


def flip_a_byte(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


def copy_run(source, target):
    shutil.copytree(source, target)  # with its subfolder drives/


@pytest.mark.parametrize("name", ["last.pt", "resume.pt", "replay_frames_240.npy"])
def test_a_flipped_byte_in_a_weight_or_frame_is_refused(finished, tmp_path, name):
    run = tmp_path / "damaged"
    copy_run(finished, run)
    path = run / name
    if name.endswith(".pt"):  # a byte inside the first tensor's data, not the zip's headers
        storage = torch.load(path, weights_only=True)
        offset = path.read_bytes().find(next(iter(storage["content"]["model" if name == "last.pt"
                                                                      else "q_net"].values()))
                                        .numpy().tobytes()[:64])
        assert offset > 0
    else:
        offset = path.stat().st_size - 100
    flip_a_byte(path, offset)
    if name == "last.pt":
        result = trainer("--eval", str(path), "--episodes", "1")
    else:
        result = trainer("--resume", str(run), "--total-steps", "300")
    assert result.returncode == 2, result.stderr
    assert name in result.stderr and "damaged" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_resume_to_fewer_steps_than_done_is_refused(finished):
    result = trainer("--resume", str(finished), "--total-steps", "100")
    assert result.returncode == 2 and "step 240" in result.stderr


def metrics_rows_written(run):
    path = run / "metrics.csv"
    return max(0, len(path.read_text().splitlines()) - 1) if path.is_file() else 0


def test_kills_at_random_moments_lose_nothing(dqn, finished, tmp_path):
    """SIGKILL or SIGTERM (seeded choice) at four moments: mid-run once a third and two thirds
    of the episodes are logged, plus a seeded random delay, and right after a resume (0.5-2 s
    into the process). Moments follow the run's progress, not the clock, so every kill lands
    while the run is going on any machine. Then --resume until done: the metrics, evaluations
    and weights equal the uninterrupted run's."""
    rng = random.Random(7)
    run = tmp_path / "killed"
    command = [sys.executable, "dqn_racer.py", *TINY, "--total-steps", "240",
               "--runs-dir", str(tmp_path), "--run-name", "killed"]
    episodes = len(rows(finished, "metrics.csv"))
    plan = [("rows", episodes // 3), ("start", None), ("rows", 2 * episodes // 3), ("start", None)]
    kills = 0
    for attempt in range(len(plan) + 3):
        process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.PIPE, text=True)
        if kills < len(plan):
            moment, rows_needed = plan[kills]
            if moment == "start":
                time.sleep(rng.uniform(0.5, 2.0))
            else:
                while metrics_rows_written(run) < rows_needed and process.poll() is None:
                    time.sleep(0.02)
                time.sleep(rng.uniform(0.0, 0.3))
            assert process.poll() is None, f"the run ended before kill {kills + 1} could land"
            process.send_signal(rng.choice([signal.SIGKILL, signal.SIGTERM]))
        _, err = process.communicate(timeout=300)
        if process.returncode == 0:
            break
        kills += 1
        assert process.returncode in (-signal.SIGKILL, 143, -signal.SIGTERM), err
        if (run / "config.json").is_file():
            command = [sys.executable, "dqn_racer.py", "--resume", str(run)]
    assert process.returncode == 0 and kills == len(plan), f"{kills} kills; {err}"
    assert rows(run, "metrics.csv") == rows(finished, "metrics.csv")
    assert rows(run, "evaluations.csv") == rows(finished, "evaluations.csv")
    for name in ("last.pt", "best.pt"):
        a, b = weights(run / name), weights(finished / name)
        assert all(torch.equal(a[k], b[k]) for k in a), f"{name} must equal the uninterrupted run's"
    assert not [name for name in os.listdir(run) if name.endswith(".tmp")], "temporary files left"


def test_sigterm_saves_and_exits_143(tmp_path):
    process = subprocess.Popen([sys.executable, "dqn_racer.py", *TINY, "--total-steps", "100000",
                                "--runs-dir", str(tmp_path), "--run-name", "term"],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    metrics = tmp_path / "term" / "metrics.csv"
    deadline = time.time() + 200
    while not (metrics.is_file() and len(metrics.read_text().splitlines()) > 3):
        assert process.poll() is None and time.time() < deadline, "the run did not start"
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    output, _ = process.communicate(timeout=200)
    assert process.returncode == 143, output
    assert "SIGTERM" in output and (tmp_path / "term" / "resume.pt").is_file()


def test_divergence_stops_with_a_message_and_keeps_the_last_good_state(tmp_path):
    result = trainer(*TINY, "--total-steps", "2000", "--learning-rate", "1e30",
                     "--optimizer", "rmsprop", "--runs-dir", str(tmp_path), "--run-name", "nan")
    assert result.returncode == 1, result.stderr
    assert "diverged" in result.stderr and "Traceback" not in result.stderr
    last, _ = plumbing.load_weights(str(tmp_path / "nan" / "last.pt"))
    assert all(torch.isfinite(t).all() for t in last.values()), "the kept weights are finite"
    summary = plumbing.read_json(str(tmp_path / "nan" / "summary.json"))
    assert summary["diverged"] and summary["step"] < 2000
