"""experiments/sweep.py on Ray's side: a new local instance even beside a stale cluster file, a
cluster node that cannot see --runs-dir refused at start, a trial's summary returned with its
exit code, and a stop that reaches the trainers through Ray, also where the run folders are not
shared."""
import json
import os
import pathlib
import shutil
import signal
import sys
import tempfile
import threading
import time

import pytest

ray = pytest.importorskip("ray")
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import sweep  # noqa: E402

ONE_TRIAL = 'seeds = [1]\nflags = "--total-steps 300"\n[variants]\na = ""\n'
# A trainer that writes the summary of a finished run, unless a file "waits" lies beside it: then
# it waits for SIGINT, says so and exits 130, as dqn_racer.py does after saving.
FAKE_TRAINER = """\
import json, os, signal, sys, time
flags = dict(zip(sys.argv[1::2], sys.argv[2::2]))
folder = os.path.join(flags["--runs-dir"], flags["--run-name"])
if os.path.exists(os.path.join(os.path.dirname(__file__), "waits")):
    signal.signal(signal.SIGINT, lambda *_: (print("saved at SIGINT", flush=True), sys.exit(130)))
    print("training", flush=True)
    time.sleep(60)
    sys.exit("no SIGINT came")
with open(os.path.join(folder, "summary.json"), "w") as f:
    json.dump({"step": int(flags["--total-steps"]), "interrupted": False}, f)
"""


def test_without_address_a_stale_cluster_file_still_starts_a_new_local_ray(monkeypatch):
    """`ray start` leaves /tmp/ray/ray_current_cluster; a plain ray.init() joins the cluster it
    names and refuses the sweep's local settings ("When connecting to an existing cluster,
    _system_config must not be provided"), or hangs on a cluster that is gone."""
    assert not ray.is_initialized()
    temp = tempfile.mkdtemp(prefix="r", dir="/tmp")  # short: Ray's socket paths must fit
    try:
        monkeypatch.setenv("RAY_TMPDIR", temp)
        os.makedirs(os.path.join(temp, "ray"))
        stale = "127.0.0.1:1"  # no cluster listens there
        pathlib.Path(temp, "ray", "ray_current_cluster").write_text(stale)
        assert sweep.run_on_ray([], 0, None, 0, 60, say=lambda text: None) == {}
        assert ray.is_initialized()
        assert ray.get_runtime_context().gcs_address != stale
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def sweep_file(tmp_path, text=ONE_TRIAL):
    path = tmp_path / "one.toml"
    path.write_text(text)
    return str(path)


def write_elsewhere(elsewhere):
    """write_probe of a node with its own disk: the folder it writes to is not the driver's."""
    def write_probe(folder, node, text):
        os.makedirs(elsewhere, exist_ok=True)
        with open(os.path.join(elsewhere, sweep.PROBE.format(node=node)), "w") as f:
            f.write(text)

    return write_probe


def test_with_an_address_a_node_that_cannot_see_the_runs_dir_is_one_line_and_exit_2(
        tmp_path, local_ray, monkeypatch, capsys):
    runs = tmp_path / "runs"
    assert sweep.nodes_not_seeing(ray, str(runs.mkdir() or runs)) == []
    assert list(runs.iterdir()) == [], "the probe files are removed"
    monkeypatch.setattr(sweep, "write_probe", write_elsewhere(str(tmp_path / "node_disk")))
    code = sweep.main([sweep_file(tmp_path), "--runs-dir", str(runs), "--address", "auto"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"sweep.py: error: --runs-dir {runs} is not shared with the Ray node")
    assert "mount it at the same path on every node" in err
    assert not (runs / "one").exists(), "no trial was started"


def on_a_node_of_its_own(monkeypatch, runs, node_disk):
    """Each attempt runs as on a node whose folder `runs` is its own `node_disk`."""
    attempt = sweep.run_attempt

    def run_attempt_on_that_node(folder, flags, *rest):
        return attempt(folder.replace(runs, node_disk),
                       [flag.replace(runs, node_disk) for flag in flags], *rest)

    monkeypatch.setattr(sweep, "run_attempt", run_attempt_on_that_node)


def test_a_trial_finished_on_a_node_without_the_runs_dir_is_not_run_again(
        tmp_path, local_ray, monkeypatch, capsys):
    """The driver's folder never gets a summary, yet the summary the task returns says the
    trial finished."""
    runs, node_disk = str(tmp_path / "runs"), str(tmp_path / "node_disk")
    monkeypatch.setattr(sweep, "TRAINER", str(tmp_path / "trainer.py"))
    (tmp_path / "trainer.py").write_text(FAKE_TRAINER)
    on_a_node_of_its_own(monkeypatch, runs, node_disk)
    trials = sweep.load_sweep(sweep_file(tmp_path), runs).trials
    assert sweep.run_on_ray(trials, 1, None, 3, 60, say=print) == {}
    out = capsys.readouterr().out
    assert "one/a_s1 finished (" in out and "its run files stay on that node" in out
    log = pathlib.Path(node_disk, "one", "a_s1", sweep.LOG).read_text()
    assert log.count("== attempt") == 1, log
    assert not os.path.exists(os.path.join(runs, "one", "a_s1", "summary.json"))


def test_a_stopped_sweep_stops_its_trainers_on_a_node_without_the_runs_dir(
        tmp_path, local_ray, monkeypatch, capsys):
    runs, node_disk = str(tmp_path / "runs"), str(tmp_path / "node_disk")
    monkeypatch.setattr(sweep, "TRAINER", str(tmp_path / "trainer.py"))
    (tmp_path / "trainer.py").write_text(FAKE_TRAINER)
    (tmp_path / "waits").write_text("")
    on_a_node_of_its_own(monkeypatch, runs, node_disk)
    log = pathlib.Path(node_disk, "one", "a_s1", sweep.LOG)

    def interrupt_once_training():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if log.is_file() and "training" in log.read_text():
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.1)

    interrupter = threading.Thread(target=interrupt_once_training)
    interrupter.start()
    code = sweep.main([sweep_file(tmp_path), "--runs-dir", runs])
    interrupter.join()
    assert code == 130, capsys.readouterr().out
    text = log.read_text()
    assert "saved at SIGINT" in text and "== stopped by the sweep" in text, text
    assert "== exit 130" in text


# A trainer that notes when it ran (in its run folder) and takes 3 seconds, asking nothing.
TIMED_TRAINER = """\
import json, os, sys, time
flags = dict(zip(sys.argv[1::2], sys.argv[2::2]))
folder = os.path.join(flags["--runs-dir"], flags["--run-name"])
start = time.time()
time.sleep(3)
with open(os.path.join(folder, "ran"), "w") as f:
    json.dump([start, time.time()], f)
with open(os.path.join(folder, "summary.json"), "w") as f:
    json.dump({"step": int(flags["--total-steps"]), "interrupted": False}, f)
"""


def test_no_more_trials_run_at_once_than_the_cluster_has_cpus(tmp_path, local_ray, monkeypatch):
    """Five one-thread trials on two CPUs: never three trainers at once. Ray alone would start
    them all, lending each attempt's CPU to the next while it waits on the stop flag."""
    monkeypatch.setattr(sweep, "TRAINER", str(tmp_path / "trainer.py"))
    (tmp_path / "trainer.py").write_text(TIMED_TRAINER)
    text = ONE_TRIAL.replace("seeds = [1]", "seeds = [1, 2, 3, 4, 5]")
    trials = sweep.load_sweep(sweep_file(tmp_path, text), str(tmp_path / "runs")).trials
    assert sweep.run_on_ray(trials, 5, None, 0, 60, say=lambda line: None) == {}
    spans = [json.loads(pathlib.Path(trial.folder, "ran").read_text()) for trial in trials]
    most = max(sum(start <= moment < end for start, end in spans) for moment, _ in spans)
    assert most == 2, f"{most} trainers ran at once on 2 CPUs: {spans}"
