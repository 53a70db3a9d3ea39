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


# --- one writer per run folder ---------------------------------------------------------------


def snapshot(folder):
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir()) if path.is_file()}


def wait_for(condition, process, what):
    deadline = time.time() + 200
    while not condition():
        assert process.poll() is None and time.time() < deadline, what
        time.sleep(0.05)


def test_a_second_writer_of_a_run_is_refused_and_the_lock_dies_with_its_process(tmp_path):
    """A trainer holds its run folder: a --resume of it while it runs (here stopped with SIGSTOP,
    so every change would be the second one's) is one line and exit 2 and changes no file;
    once the first is killed (SIGKILL: no clean-up ran) the run resumes."""
    run = tmp_path / "one"
    first = subprocess.Popen([sys.executable, "dqn_racer.py", *TINY, "--total-steps", "100000",
                              "--runs-dir", str(tmp_path), "--run-name", "one"], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: (run / "resume.pt").is_file(), first, "the first run did not save")
        first.send_signal(signal.SIGSTOP)
        time.sleep(0.5)  # a save in progress is left as it is: the snapshot is taken after
        before = snapshot(run)
        step = plumbing.read_verified(str(run / "resume.pt"), "resume file")["step"]
        second = trainer("--resume", str(run), "--total-steps", str(step + 40))
        assert second.returncode == 2, second.stderr
        assert len(second.stderr.strip().splitlines()) == 1 and "in use" in second.stderr, (
            second.stderr)
        assert snapshot(run) == before, "the refused writer must not touch the run's files"
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    step = plumbing.read_verified(str(run / "resume.pt"), "resume file")["step"]
    third = trainer("--resume", str(run), "--total-steps", str(step + 40))
    assert third.returncode == 0, f"a killed run leaves no stale lock: {third.stderr}"


def test_a_new_run_into_a_folder_another_process_holds_writes_nothing(tmp_path):
    """Two trainers started together on one --run-name: the second finds the folder held (the
    first made it and has not yet written config.json) and writes nothing into it."""
    run = tmp_path / "same"
    run.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time\n"
                               "f = open(sys.argv[1], 'a')\nfcntl.flock(f, fcntl.LOCK_EX)\n"
                               "print('held', flush=True)\ntime.sleep(300)", str(run / "lock")],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        result = trainer(*TINY, "--total-steps", "80", "--runs-dir", str(tmp_path),
                         "--run-name", "same")
    finally:
        holder.kill()
        holder.wait()
    assert result.returncode == 2 and "in use" in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert sorted(os.listdir(run)) == ["lock"], "no config.json, no CSV row"


# --- a run at its total steps, marked interrupted ---------------------------------------------


def test_a_run_stopped_while_saving_its_last_step_is_finished_by_resume(dqn, finished, tmp_path,
                                                                         monkeypatch):
    """SIGTERM during the save of the last step: the run holds all its steps but says it was
    interrupted (exit 143). --resume finishes it: the summary, exit 0, the same run as the
    uninterrupted one, and the sweep counts it done."""
    save = plumbing.save_resume

    def save_then_sigterm(run_dir, state, logs):
        save(run_dir, state, logs)
        if state.step == 240:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(plumbing, "save_resume", save_then_sigterm)
    stopped = dqn.main([*TINY, "--total-steps", "240", "--runs-dir", str(tmp_path),
                        "--run-name", "late"])
    monkeypatch.undo()
    assert stopped["step"] == 240 and stopped["interrupted"]
    assert plumbing.exit_code(stopped) == 143
    run = tmp_path / "late"
    resumed = dqn.main(["--resume", str(run)])
    assert plumbing.exit_code(resumed) == 0 and resumed["step"] == 240
    summary = plumbing.read_json(str(run / "summary.json"))
    assert summary["interrupted"] is False and summary["step"] == 240, (
        "what experiments/sweep.py counts as a finished trial")
    assert rows(run, "metrics.csv") == rows(finished, "metrics.csv")
    a, b = weights(run / "last.pt"), weights(finished / "last.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


# --- what the run files hold: checked like the command line ------------------------------------


def refused_in_one_line(dqn, capsys, argv):
    """(exit code, the one line on stderr) of dqn.main(argv), which must exit."""
    with pytest.raises(SystemExit) as exit_info:
        dqn.main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return exit_info.value.code, err


def rewrite_resume_file(run, edit):
    content = plumbing.read_verified(str(run / "resume.pt"), "resume file")
    edit(content)
    plumbing.save_verified(str(run / "resume.pt"), "resume file", content)  # a valid checksum


def setter(*keys, value):
    def edit(content):
        for key in keys[:-1]:
            content = content[key]
        content[keys[-1]] = value
    return edit


def set_item(*keys, index, value):
    def edit(content):
        for key in keys:
            content = content[key]
        content[index] = value
    return edit


CRAFTED_RESUME = {
    "a step as a string": (setter("step", value="240"), "step"),
    "a negative step": (setter("step", value=-5), "step"),
    "a fractional step": (setter("step", value=120.5), "step"),
    "a negative update count": (setter("updates", value=-1), "updates"),
    "rolling as a list": (setter("rolling", value=[0.5, 0.25]), "rolling"),
    "an RNG state of another generator": (setter("episode_rng_state", "bit_generator",
                                                 value="MT19937"), "PCG64"),
    "numpy's RNG key as a list": (lambda c: c.update(numpy_rng=("MT19937", [1, 2], 0, 0, 0.0)),
                                  "numpy_rng"),
    "an episode seed as a string": (setter("episode_seed", value="1"), "episode_seed"),
    "replay actions out of range": (set_item("replay", "actions", index=5, value=7), "actions"),
    "episode actions out of range": (set_item("episode_actions", index=0, value=9),
                                     "episode_actions"),
    "a negative replay count": (setter("replay", "num_added", value=-3), "num_added"),
    "replay rewards of another length": (setter("replay", "rewards", value=torch.zeros(1)),
                                         "replay"),
    "the optimizer's learning rate 10": (lambda c: c["optimizer"]["param_groups"][0].update(
        lr=10.0), "lr"),
    "an optimizer moment of another shape": (lambda c: c["optimizer"]["state"][0].update(
        exp_avg=torch.zeros(3)), "optimizer"),
    "a log position as a string": (setter("logs", "metrics.csv", value=("x", "y")), "logs"),
}


@pytest.mark.parametrize("case", CRAFTED_RESUME)
def test_a_resume_file_holding_what_the_run_cannot_use_is_refused(dqn, finished, tmp_path,
                                                                  capsys, case):
    """A resume file with a valid checksum whose content this run cannot use (the wrong type,
    shape, range, or a setting that disagrees with config.json) is one line and exit 2, and
    the run's files stay as they were."""
    edit, named = CRAFTED_RESUME[case]
    run = tmp_path / "crafted"
    copy_run(finished, run)
    rewrite_resume_file(run, edit)
    before = snapshot(run)
    code, err = refused_in_one_line(dqn, capsys, ["--resume", str(run), "--total-steps", "300"])
    assert code == 2 and "resume.pt" in err and named in err, err
    assert snapshot(run) == before


def test_a_second_run_of_the_same_name_is_refused_and_the_first_resumes(dqn, tmp_path, capsys):
    """Training into a folder that holds a run is one line naming --resume; the refused attempt
    lets go of the folder, so the same process can then resume it."""
    flags = [*TINY, "--runs-dir", str(tmp_path), "--run-name", "mine"]
    dqn.main([*flags, "--total-steps", "40"])
    code, err = refused_in_one_line(dqn, capsys, [*flags, "--total-steps", "40"])
    assert code == 2 and "already holds a run; continue it with --resume" in err, err
    assert dqn.main(["--resume", str(tmp_path / "mine"), "--total-steps", "80"])["step"] == 80


def test_a_falling_rate_is_checked_against_its_range(dqn, tmp_path, capsys):
    """Past --lr-decay-start the saved rate may be any value in [0, lr], since the line depends
    on --total-steps, which a resume may change; above lr it is refused."""
    dqn.main([*TINY, "--total-steps", "120", "--lr-decay-start", "40", "--runs-dir",
              str(tmp_path), "--run-name", "falling"])
    run = tmp_path / "falling"
    rewrite_resume_file(run, lambda c: c["optimizer"]["param_groups"][0].update(lr=10.0))
    code, err = refused_in_one_line(dqn, capsys, ["--resume", str(run), "--total-steps", "160"])
    assert code == 2 and "lr is 10.0, the run's falling rate lies in [0, 0.0001]" in err, err
    # the refused attempt let go of the run folder: the same process resumes it at once
    rewrite_resume_file(run, lambda c: c["optimizer"]["param_groups"][0].update(lr=5e-5))
    assert dqn.main(["--resume", str(run), "--total-steps", "160"])["step"] == 160


@pytest.fixture(scope="module")
def finished_prioritized(dqn, tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    dqn.main([*TINY, "--prioritized", "--total-steps", "80", "--runs-dir", str(runs),
              "--run-name", "per"])
    return runs / "per"


@pytest.mark.parametrize("key, value", [("capacity", 2**20), ("alpha", 0.1)])
def test_a_heap_of_other_settings_is_refused_before_it_is_built(dqn, finished_prioritized,
                                                                tmp_path, capsys, key, value):
    """The heap's capacity must be --replay-size (a crafted 2**31 would allocate 32 GB), its
    alpha --per-alpha."""
    run = tmp_path / "crafted"
    copy_run(finished_prioritized, run)
    rewrite_resume_file(run, setter("replay", "heap", key, value=value))
    code, err = refused_in_one_line(dqn, capsys, ["--resume", str(run), "--total-steps", "120"])
    assert code == 2 and key in err and str(value) in err


CRAFTED_CONFIG = {
    "gamma 5": ('"gamma": 0.99', '"gamma": 5.0', "--gamma must be in [0, 1]"),
    "double as a string": ('"double": true', '"double": "false"', "--double must be of type bool"),
    "obs size as a string": ('"obs_size": 36', '"obs_size": "36"',
                             "--obs-size must be of type int"),
    "an unknown track": ('"track": "easy"', '"track": "v9"', "v9"),
    "a nan learning rate": ('"learning_rate": 0.0001', '"learning_rate": NaN', "finite"),
    "a list": (None, "[1, 2]", "holds list"),
    "null": (None, "null", "holds NoneType"),
}


@pytest.mark.parametrize("case", CRAFTED_CONFIG)
def test_a_config_json_is_checked_like_the_command_line(dqn, finished, tmp_path, capsys, case):
    """--resume checks config.json with the command line's rules (types, ranges, choices):
    "gamma": 5.0 would train and "double": "false" would switch Double DQN on."""
    old, new, message = CRAFTED_CONFIG[case]
    run = tmp_path / "edited"
    copy_run(finished, run)
    text = (run / "config.json").read_text()
    assert old is None or old in text
    (run / "config.json").write_text(new if old is None else text.replace(old, new))
    before = snapshot(run)
    code, err = refused_in_one_line(dqn, capsys, ["--resume", str(run), "--total-steps", "300"])
    assert code == 2 and "config.json" in err and message in err, err
    assert snapshot(run) == before


def rewrite_checkpoint(source, target, edit):
    content = plumbing.read_verified(str(source), "checkpoint")
    edit(content)
    plumbing.save_verified(str(target), "checkpoint", content)


@pytest.mark.parametrize("case, edit, message", [
    ("traffic as a string", setter("config", "args", "traffic", value="200"), "--traffic"),
    ("obs size as a string", setter("config", "obs_size", value="36"), "--obs-size"),
    ("args as a list", setter("config", "args", value=[1]), "args"),
    ("a nan weight", lambda c: next(iter(c["model"].values())).view(-1).__setitem__(
        0, float("nan")), "nan or inf"),
    ("an inf weight", lambda c: next(iter(c["model"].values())).view(-1).__setitem__(
        0, float("inf")), "nan or inf"),
])
def test_a_checkpoint_holding_what_cannot_drive_is_refused(dqn, finished, tmp_path, capsys,
                                                          case, edit, message):
    path = tmp_path / "crafted.pt"
    rewrite_checkpoint(finished / "last.pt", path, edit)
    code, err = refused_in_one_line(dqn, capsys, ["--eval", str(path), "--episodes", "1",
                                                  "--eval-laps", "1", "--threads", "1"])
    assert code == 2 and "crafted.pt" in err and message in err, err


# --- signals during start-up and a full disk --------------------------------------------------

INTERRUPT = """\
import os, signal, sys
sys.path.insert(0, os.getcwd())
import dqn_racer, trainer_plumbing
owner = dqn_racer.TrainingState if sys.argv[1] == "__init__" else trainer_plumbing
original = getattr(owner, sys.argv[1])
def interrupted(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGINT)
    return original(*args, **kwargs)
setattr(owner, sys.argv[1], interrupted)
sys.argv = ["dqn_racer.py", *sys.argv[2:]]
dqn_racer.cli()
"""


@pytest.mark.parametrize("moment", ["__init__", "read_frames_into"])
def test_ctrl_c_during_start_up_is_one_line_and_exit_130(finished, tmp_path, moment):
    """Ctrl-C while the training state is built (a new run) or while a resumed run is read."""
    if moment == "__init__":
        argv = [*TINY, "--total-steps", "80", "--runs-dir", str(tmp_path), "--run-name", "x"]
    else:
        copy_run(finished, tmp_path / "x")
        argv = ["--resume", str(tmp_path / "x"), "--total-steps", "300"]
    result = subprocess.run([sys.executable, "-c", INTERRUPT, moment, *argv], cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 130, result.stderr
    assert "Traceback" not in result.stderr and "SIGINT" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_FSIZE stands for a full disk")
def test_a_full_disk_inside_torch_save_is_one_line_and_exit_1(tmp_path):
    """Files may grow to 300 kB only: the first checkpoint (450 kB) fails inside torch.save, as
    on a full disk; one line naming the file, exit 1, and no temporary file left."""
    import resource

    def small_disk():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails instead
        resource.setrlimit(resource.RLIMIT_FSIZE,
                           (300_000, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))

    result = subprocess.run([sys.executable, "dqn_racer.py", *TINY, "--total-steps", "80",
                             "--runs-dir", str(tmp_path), "--run-name", "full"], cwd=ROOT,
                            capture_output=True, text=True, timeout=300, preexec_fn=small_disk)
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr and "step_40.pt" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not [name for name in os.listdir(tmp_path / "full") if name.endswith(".tmp")]
