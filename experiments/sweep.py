"""Run a paper experiment as one command: its variants x seeds of dqn_racer.py, on Ray.

    python experiments/sweep.py experiments/sweeps/fig11.toml --out results
    python experiments/sweep.py experiments/sweeps/*.toml --address auto    # an existing cluster
    python experiments/sweep.py experiments/sweeps/fig11.toml --dry-run     # the plan, no runs
    python experiments/sweep.py experiments/sweeps/fig11.toml --report      # tables so far

A sweep file (experiments/sweeps/*.toml) holds the trainer flags all its trials share, the
variants (name -> their own flags), the seeds, each trial's resources and the figures. A trial
is one `python dqn_racer.py` run in its own folder <runs-dir>/<runs>/<variant>_s<seed> (<runs>:
the file's `runs`, else its name). The run folders are the sweep's whole state: a finished trial
(summary.json not interrupted, at its total steps) is skipped, any other continues with
`dqn_racer.py --resume` where it saved (or starts again if it never saved), so the same command
goes on where a stopped or killed sweep was, on any machine that sees the folders. A trial that
fails is tried again up to --retries times and then reported; exit code 2 of the trainer (bad
input) is reported at once. Trials of several files that share a folder run once; a second copy of
a running sweep finds its trials' folders held by their trainers (one writer per run folder) and
reports them failed at once, leaving the folders to the first.

At the end it writes <out>/<name>_evaluations.csv (every trial's evaluations.csv rows with sweep,
variant and seed), draws the file's figures with plot_runs.py or eval_checkpoints.py once their
trials have finished, and prints the last evaluation of each variant: the mean over its finished
seeds and the lowest and highest; --report writes the same for the trials finished so far and
runs nothing (a study stopped part way, or one whose trials ran elsewhere); of a finished trial
it takes the evaluations.csv rows its summary.json counts, not rows added later. Exit codes: 0
every trial finished, 1 some failed, 2 a bad sweep file (nothing started) or a damaged
evaluations.csv, 130 stopped (Ctrl-C or SIGTERM; the running trials saved).
"""
import argparse
import contextlib
import csv
import ctypes
import dataclasses
import glob
import json
import math
import os
import pathlib
import re
import shlex
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))
import dqn_racer  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402

TRAINER = str(ROOT / "dqn_racer.py")
SWEEP_KEYS = {"description", "runs", "seeds", "flags", "variants", "resources", "evaluation",
              "figures", "peers", "compare"}
COMPARE_KEYS = {"file", "variants"}
RESOURCE_KEYS = {"threads", "gpus"}
EVALUATION_KEYS = {"flags", "columns"}
FIGURE_KEYS = {"out", "groups", "evaluations", "metric", "until", "smooth", "window", "title"}
SUMMARY_COLUMNS = ("mean_turns_completed", "laps", "crashes_per_lap")
# Trainer settings the sweep sets itself, per trial.
SET_BY_SWEEP = ("run_name", "runs_dir", "seed", "resume", "eval", "threads", "device")
# Settings a run folder may differ in from its trial and still be that trial's run. The length
# is where a run stops, not what it learns: a 150,000-step study continues a 75,000-step one's
# runs, and a run trained longer has the shorter trial's first steps (scored at its end).
NOT_COMPARED = ("runs_dir", "resume", "device", "threads", "checkpoint_every", "tensorboard",
                "total_steps")
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
RESUME_FILES = ("resume.pt", "resume.state")  # the trainer's newer name first
LOG = "sweep.log"  # in each run folder: every attempt's command and the trainer's output
PROBE = ".sweep-sees-{node}"  # written in --runs-dir by a task on each node, read by the driver


class SweepError(ValueError):
    """A bad sweep file or a run folder that belongs to other settings: nothing is started."""


@dataclasses.dataclass(eq=False)
class Trial:
    variant: str
    seed: int
    folder: str
    flags: list      # the trainer's flags for a fresh start, without --threads and --device
    settings: dict   # the trainer's settings those flags give (what config.json will hold)
    threads: int
    gpus: float

    @property
    def name(self):
        return os.path.join(os.path.basename(os.path.dirname(self.folder)),
                            os.path.basename(self.folder))


@dataclasses.dataclass
class Sweep:
    name: str
    runs_folder: str
    trials: list
    columns: tuple
    figures: list
    peers: list = dataclasses.field(default_factory=list)  # folders of peers' runs
    compared: dict = dataclasses.field(default_factory=dict)  # {variant: runs} of an earlier study


# ---------------------------------------------------------------------------------------------
# The sweep file.
# ---------------------------------------------------------------------------------------------


def check_keys(table, allowed, where):
    if not isinstance(table, dict):
        raise SweepError(f"{where} must be a table, got {table!r}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise SweepError(f"{where}: unknown key {unknown[0]!r}; the keys are {sorted(allowed)}")


def flag_list(value, where):
    if not isinstance(value, str):
        raise SweepError(f"{where} must be a string of trainer flags, got {value!r}")
    try:
        return shlex.split(value)
    except ValueError as error:  # an unbalanced quote
        raise SweepError(f"{where}: {error} in {value!r}") from None


def trainer_settings(flags, where):
    """(the flags given, the trainer's settings they give: a dict of dqn_racer.Args), checked by
    the trainer's own parser and validate(); SweepError naming the first problem."""
    parser = plumbing.build_parser(dqn_racer.Args, add_help=False)  # --help: not a setting

    def refuse(message):
        raise SweepError(f"{where}: {message}")

    parser.error = refuse  # argparse would print the usage and exit
    given = vars(parser.parse_args(flags))
    try:
        args = dqn_racer.Args(**given)
        plumbing.validate(args)
    except ValueError as error:
        raise SweepError(f"{where}: {error}") from None
    return given, dataclasses.asdict(args)


def check_figure(figure, variants, where):
    check_keys(figure, FIGURE_KEYS, where)
    out = figure.get("out")
    if not isinstance(out, str) or not NAME.fullmatch(out) or not out.endswith(".png"):
        raise SweepError(f"{where}: 'out' must be the name of a .png file (no folder: it goes "
                         f"into --out), got {out!r}")
    if ("groups" in figure) == ("evaluations" in figure):
        raise SweepError(f"{where}: give either 'groups' (label = variant, drawn by plot_runs.py) "
                         f"or 'evaluations' (variants, drawn by eval_checkpoints.py)")
    named = (list(figure["groups"].values()) if isinstance(figure.get("groups"), dict)
             else figure.get("evaluations"))
    if not isinstance(named, list) or not named:
        raise SweepError(f"{where}: 'groups' must be a table label = variant, 'evaluations' a "
                         f"list of variants")
    for variant in named:
        if not isinstance(variant, str) or variant not in variants:
            raise SweepError(f"{where}: no variant {variant!r}")
    import plot_runs

    if figure.get("metric", "rolling_reward") not in plot_runs.METRICS:
        raise SweepError(f"{where}: metric {figure['metric']!r} is unknown; choose one of "
                         f"{plot_runs.METRICS}")
    for key in ("until", "smooth", "window"):
        if key in figure and (type(figure[key]) is not int or figure[key] <= 0):
            raise SweepError(f"{where}: {key} must be a positive integer, got {figure[key]!r}")


def load_sweep(path, runs_dir):
    """The Sweep of one file, every trial's flags checked by the trainer; SweepError if not."""
    name = pathlib.Path(path).stem
    try:
        with open(path, "rb") as f:
            spec = tomllib.load(f)
    except OSError as error:
        raise SweepError(f"{path}: {error.strerror}") from None
    except UnicodeDecodeError as error:
        raise SweepError(f"{path}: not UTF-8 text, as TOML must be ({error.reason} at byte "
                         f"{error.start})") from None
    except tomllib.TOMLDecodeError as error:  # a variant named twice is one of these
        raise SweepError(f"{path}: not valid TOML ({error})") from None
    check_keys(spec, SWEEP_KEYS, path)
    seeds = spec.get("seeds")
    if (not isinstance(seeds, list) or not seeds
            or not all(type(seed) is int and seed >= 0 for seed in seeds)):
        raise SweepError(f"{path}: 'seeds' must be a list of non-negative integers, "
                         f"got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"{path}: a seed is listed twice in {seeds}")
    variants = spec.get("variants")
    if not isinstance(variants, dict) or not variants:
        raise SweepError(f"{path}: no [variants] table (name = \"its trainer flags\")")
    resources = spec.get("resources", {})
    check_keys(resources, RESOURCE_KEYS, f"{path} [resources]")
    threads, gpus = resources.get("threads", 1), resources.get("gpus", 0)
    if type(threads) is not int or threads < 1:
        raise SweepError(f"{path}: [resources] threads must be an integer >= 1, got {threads!r}")
    if type(gpus) not in (int, float) or gpus < 0:
        raise SweepError(f"{path}: [resources] gpus must be a number >= 0, got {gpus!r}")
    evaluation = spec.get("evaluation", {})
    check_keys(evaluation, EVALUATION_KEYS, f"{path} [evaluation]")
    columns = evaluation.get("columns", SUMMARY_COLUMNS)
    if not isinstance(columns, (list, tuple)):
        raise SweepError(f"{path}: [evaluation] columns must be a list, got {columns!r}")
    for column in columns:
        if column not in plumbing.EVALUATIONS:
            raise SweepError(f"{path}: [evaluation] column {column!r} is not one of the "
                             f"trainer's evaluations.csv columns {plumbing.EVALUATIONS}")
    runs = spec.get("runs", name)
    if not isinstance(runs, str) or not NAME.fullmatch(runs):
        raise SweepError(f"{path}: 'runs' must be a folder name, got {runs!r}")
    runs_folder = os.path.join(os.path.abspath(runs_dir), runs)
    shared = (flag_list(spec.get("flags", ""), f"{path}: 'flags'")
              + flag_list(evaluation.get("flags", ""), f"{path}: [evaluation] flags"))

    trials = []
    for variant, value in variants.items():
        where = f"{path}: variant {variant!r}"
        if not NAME.fullmatch(variant):
            raise SweepError(f"{where}: a variant name must be letters, digits and _.+- "
                             f"(it names run folders)")
        flags = shared + flag_list(value, where)
        given, _ = trainer_settings(flags, where)
        for key in SET_BY_SWEEP:
            if key in given:
                raise SweepError(f"{where}: --{key.replace('_', '-')} is set by the sweep")
        for seed in seeds:
            run_name = f"{variant}_s{seed}"
            trial_flags = flags + ["--seed", str(seed), "--runs-dir", runs_folder,
                                   "--run-name", run_name]
            _, settings = trainer_settings(trial_flags, where)
            trials.append(Trial(variant, seed, os.path.join(runs_folder, run_name), trial_flags,
                                settings, threads, gpus))
    peers = spec.get("peers", [])
    if not isinstance(peers, list) or not all(isinstance(p, str) and NAME.fullmatch(p)
                                              for p in peers):
        raise SweepError(f"{path}: 'peers' must be a list of names of peers' runs "
                         f"(<name>_s<seed> in the runs folder, e.g. experiments/sb3_peer.py's)")
    peer_folders = [os.path.join(runs_folder, f"{peer}_s{seed}") for peer in peers
                    for seed in seeds]
    compared = load_compare(spec.get("compare"), variants, seeds, path)
    figures = spec.get("figures", [])
    if not isinstance(figures, list):
        raise SweepError(f"{path}: figures must be [[figures]] tables")
    for index, figure in enumerate(figures):
        check_figure(figure, variants, f"{path}: figure {index + 1}")
    return Sweep(name, runs_folder, trials, tuple(columns), figures, peer_folders, compared)


def load_compare(compare, variants, seeds, path):
    """The runs a study is compared with instead of running them again: `compare = {file =
    "results/<study>_heldout.csv", variants = [...]}`, the file relative to the project, or a
    list of such tables whose runs of one variant are joined (a peer's seeds from two reports)."""
    if compare is None:
        return {}
    tables = compare if isinstance(compare, list) else [compare]
    if not tables or not all(isinstance(table, dict) for table in tables):
        raise SweepError(f"{path}: 'compare' must be a table {{file = ..., variants = [...]}} "
                         f"or a list of them")
    import study_report

    groups = {}
    for table in tables:
        check_keys(table, COMPARE_KEYS, f"{path} compare")
        file, names = table.get("file"), table.get("variants")
        if not isinstance(file, str) or not file:
            raise SweepError(f"{path}: compare needs file, an earlier report's "
                             f"<study>_heldout.csv")
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise SweepError(f"{path}: compare needs variants, a list of that file's variant "
                             f"names")
        if set(names) & set(variants):
            raise SweepError(f"{path}: compare's {sorted(set(names) & set(variants))} is also a "
                             f"variant of this study: rename one")
        try:
            read = study_report.read_heldout(os.path.join(ROOT, file), names, seeds)
        except ValueError as error:
            raise SweepError(f"{path}: compare: {error}") from None
        for variant, runs in read.items():
            twice = sorted({run["run"] for run in groups.get(variant, [])}
                           & {run["run"] for run in runs})
            if twice:
                raise SweepError(f"{path}: compare: runs {', '.join(twice)} come from two of "
                                 f"its files")
            groups.setdefault(variant, []).extend(runs)
    return groups


def differences(settings, saved):
    """The settings (names) in which a run's config.json differs from a trial's."""
    return [key for key in settings
            if key in saved and key not in NOT_COMPARED and saved[key] != settings[key]]


def distinct_trials(sweeps):
    """The trials of all sweeps, one per run folder; SweepError where two give one folder
    different settings or where a folder's config.json belongs to other settings."""
    by_folder = {}
    for sweep in sweeps:
        for trial in sweep.trials:
            first = by_folder.setdefault(trial.folder, trial)
            shorter, longer = sorted((first, trial), key=lambda t: t.settings["total_steps"])
            by_folder[trial.folder] = longer  # the longer trial continues the shorter one
            differ = differences(longer.settings, shorter.settings)
            if differ:
                raise SweepError(f"two sweep files give {trial.folder} different settings "
                                 f"({', '.join(differ)})")
    for folder, trial in by_folder.items():
        config = os.path.join(folder, "config.json")
        if os.path.isfile(config):
            try:
                saved = plumbing.saved_settings(plumbing.read_json(config), config)
            except ValueError as error:  # it names the file
                raise SweepError(str(error)) from None
            differ = differences(trial.settings, saved)
            if differ:
                key = differ[0]
                raise SweepError(f"{folder} was run with --{key.replace('_', '-')} {saved[key]}, "
                                 f"the sweep asks {trial.settings[key]}: move that folder away "
                                 f"or name the variant differently")
    return list(by_folder.values())


# ---------------------------------------------------------------------------------------------
# One trial: its state on disk, and one attempt at it on a Ray worker.
# ---------------------------------------------------------------------------------------------


def read_summary(folder):
    """The run's summary.json as a dict ({} while there is none or it cannot be read)."""
    try:
        with open(os.path.join(folder, "summary.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def finished(folder, total_steps):
    """Whether the run in `folder` trained to the end: its summary.json at total_steps and not
    interrupted, or past total_steps (a longer study's run)."""
    return trained_to_the_end(read_summary(folder), total_steps)


def trained_to_the_end(summary, total_steps):
    """Whether the summary's run got through total_steps: it ended there or went past it."""
    step = summary.get("step", 0)
    return step > total_steps or (step == total_steps and summary.get("interrupted") is False)


def resume_file(folder):
    """The run's resume file (resume.pt, or the older resume.state), or None."""
    for name in RESUME_FILES:
        if os.path.isfile(os.path.join(folder, name)):
            return os.path.join(folder, name)
    return None


def trainer_command(folder, flags, threads, device, total_steps):
    """Continue the run in `folder` to `total_steps` if it saved a resume file, else start it
    with `flags`."""
    where = ["--threads", str(threads), "--device", device]
    if resume_file(folder):
        return [sys.executable, TRAINER, "--resume", folder, "--total-steps", str(total_steps),
                *where]
    return [sys.executable, TRAINER, *flags, *where]


def next_step(code, done, resumable, attempts, retries):
    """What follows an attempt that ended with exit `code` (None: Ray lost the worker or its
    node): 'done', 'failed' (bad input, exit 2, fails again; or no attempts left), else
    'resume' or 'restart'."""
    if done:
        return "done"
    if code == 2 or attempts > retries:
        return "failed"
    return "resume" if resumable else "restart"


def trainer_signals():
    """Popen's preexec_fn: the trainer takes SIGINT and SIGTERM (a Ray worker blocks them, and a
    child inherits that), and on Linux gets SIGTERM when the worker that started it dies, so a
    killed sweep leaves no trainer writing to the run folder."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, signal.SIG_DFL)
    if sys.platform == "linux":
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG


class StopFlag:
    """The sweep's stop, as a Ray actor: every attempt on every node asks it once a second, so
    a stop reaches the trainers whether or not their node sees the driver's run folders."""

    def __init__(self):
        self.stopped = False

    def stop(self):
        self.stopped = True

    def is_set(self):
        return self.stopped


def stop_requested(stop_flag):
    """Whether the sweep asked its trials to stop, or is gone (the flag died with its driver);
    a flag too busy to answer within a minute has not asked."""
    import ray

    try:
        return ray.get(stop_flag.is_set.remote(), timeout=60)
    except ray.exceptions.RayActorError:
        return True
    except ray.exceptions.GetTimeoutError:
        return False


def run_attempt(folder, flags, threads, device, total_steps, attempt, stop_flag):
    """One attempt at a trial (a Ray task): start or resume the trainer, append its output to
    the run folder's sweep.log; return (exit code, the run's summary.json as a dict, the node's
    host name): the code is negative for the signal that ended it, None if the sweep stopped
    before it started. The summary comes back with the code, so a trial that finished on a
    node without the driver's run folders is not run again. When the sweep stops, the trainer
    gets SIGINT, saves and ends."""
    os.makedirs(folder, exist_ok=True)
    if stop_requested(stop_flag):
        return None, read_summary(folder), socket.gethostname()
    command = trainer_command(folder, flags, threads, device, total_steps)
    with open(os.path.join(folder, LOG), "a") as log:
        log.write(f"== attempt {attempt}, {socket.gethostname()}, {time.strftime('%F %T')}: "
                  f"{shlex.join(command)}\n")
        log.flush()
        start = time.perf_counter()
        trainer = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, cwd=ROOT,
                                   preexec_fn=trainer_signals)
        while trainer.poll() is None:
            if stop_requested(stop_flag):
                trainer.send_signal(signal.SIGINT)
                trainer.wait()
                log.write("== stopped by the sweep\n")
            with contextlib.suppress(subprocess.TimeoutExpired):
                trainer.wait(timeout=1)
        log.write(f"== exit {trainer.returncode} after {time.perf_counter() - start:.1f} s\n")
    return trainer.returncode, read_summary(folder), socket.gethostname()


def last_words(folder):
    """The last line the trainer wrote in the run's sweep.log (its error message)."""
    try:
        with open(os.path.join(folder, LOG), errors="replace") as f:
            lines = [line.strip() for line in f if line.strip() and not line.startswith("== ")]
    except OSError:
        return ""
    return lines[-1] if lines else ""


def latest_row(path):
    """The last row of a CSV as a dict (or None): the header and the file's last line only, so
    polling a long metrics.csv stays cheap."""
    try:
        with open(path, "rb") as f:
            header = f.readline().decode()
            f.seek(0, os.SEEK_END)
            f.seek(max(len(header), f.tell() - 4096))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    if not lines or not lines[-1]:
        return None
    row = next(csv.DictReader([header, lines[-1]]))
    return None if None in row.values() else row  # a half-written last line


# ---------------------------------------------------------------------------------------------
# Running the trials on Ray, with progress.
# ---------------------------------------------------------------------------------------------


def duration(seconds):
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


def current_step(trial):
    """The step of the trial's latest metrics.csv row (0 before its first episode ends)."""
    row = latest_row(os.path.join(trial.folder, "metrics.csv"))
    return (int(row["step"]), float(row["steps_per_second"])) if row else (0, 0.0)


class Progress:
    """Trials done, running and failed, and an ETA: the steps left over the summed steps/s of
    the running trials (each trial's own speed, from its latest metrics.csv row)."""

    def __init__(self, total, done):
        self.total, self.done, self.failed = total, done, 0
        self.submitted_at = {}

    def watch(self, trial):
        self.submitted_at[trial] = current_step(trial)[0]

    def line(self, active):
        # Running = metrics.csv moved since submission. Not "since the last look": a learning
        # trainer writes a row every 5-15 s, so a look right after another would miss it.
        running, rate, left = 0, 0.0, 0
        for trial in active:
            step, steps_per_second = current_step(trial)
            if step != self.submitted_at.get(trial, 0):
                running += 1
                rate += steps_per_second
            left += max(trial.settings["total_steps"] - step, 0)
        eta = f"ETA {duration(left / rate)}" if rate > 0 else "no ETA yet"
        return (f"{time.strftime('%H:%M:%S')} {self.done}/{self.total} done, {running} running, "
                f"{len(active) - running} starting or waiting, {self.failed} failed; {eta}")


class Scheduler:
    """The trials' Ray tasks: one attempt each, the next one submitted when an attempt ends
    unfinished, until each trial is done or failed. No more trials run than the cluster has
    CPUs for their threads: Ray itself would start more, as it lends a task's CPUs to others
    while the task waits on ray.get (each attempt asks the stop flag once a second)."""

    def __init__(self, ray, retries, progress, say):
        self.ray, self.retries, self.progress, self.say = ray, retries, progress, say
        self.has_gpu = ray.cluster_resources().get("GPU", 0) > 0
        self.cpus = ray.cluster_resources().get("CPU", 1)
        self.stop_flag = ray.remote(num_cpus=0)(StopFlag).remote()
        ray.get(self.stop_flag.is_set.remote())  # alive before any attempt asks it
        self.task = ray.remote(run_attempt)
        self.attempts, self.running, self.failed, self.submitted = {}, {}, {}, {}
        self.waiting = []

    def submit(self, trial):
        """Queue the trial's first attempt; it starts when there are CPUs for it."""
        self.waiting.append(trial)
        self.start_waiting()

    def start_waiting(self):
        while self.waiting and (not self.running or self.waiting[0].threads
                                <= self.cpus - sum(t.threads for t in self.running.values())):
            self.start(self.waiting.pop(0))

    def start(self, trial):
        self.attempts[trial] = self.attempts.get(trial, 0) + 1
        gpus = trial.gpus if self.has_gpu else 0
        options = self.task.options(num_cpus=trial.threads, num_gpus=gpus, max_retries=0,
                                    name=trial.name)
        ref = options.remote(trial.folder, trial.flags, trial.threads, "cuda" if gpus else "cpu",
                             trial.settings["total_steps"], self.attempts[trial], self.stop_flag)
        self.running[ref] = trial
        self.submitted[trial] = time.monotonic()
        self.progress.watch(trial)

    def settle(self, ref):
        """Take an ended attempt: the trial is done, failed, or has its next attempt submitted."""
        trial = self.running.pop(ref)
        total_steps = trial.settings["total_steps"]
        try:
            code, summary, host = self.ray.get(ref)
            ending = f"exit {code}"
        except self.ray.exceptions.RayError as error:  # the worker or its node died
            code, summary, host, ending = None, {}, "", str(error).strip().splitlines()[0]
        attempts = self.attempts[trial]
        seen_here = finished(trial.folder, total_steps)
        step = next_step(code, seen_here or trained_to_the_end(summary, total_steps),
                         resume_file(trial.folder) is not None, attempts, self.retries)
        if step == "done":
            self.progress.done += 1
            self.say(f"{trial.name} finished ({time.monotonic() - self.submitted[trial]:.1f} s "
                     f"since its last attempt was submitted)")
            if not seen_here:
                self.say(f"{trial.name} finished on {host}, whose {trial.folder} is not the "
                         f"one here: its run files stay on that node")
        elif step == "failed":
            self.progress.failed += 1
            self.failed[trial] = f"{ending} in attempt {attempts}: {last_words(trial.folder)}"
            self.say(f"{trial.name} FAILED, {self.failed[trial]}")
        else:
            self.say(f"{trial.name} attempt {attempts} ended ({ending}): {step} "
                     f"(attempt {attempts + 1} of {self.retries + 1})")
            self.waiting.insert(0, trial)  # a trial under way goes on before new ones start
        self.start_waiting()

    def stop(self):
        """Every unfinished trial saves and ends: the running ones get SIGINT, the waiting ones
        do not start."""
        self.say(f"stopping: the {len(self.running)} unfinished trials save their state")
        self.ray.get(self.stop_flag.stop.remote())
        self.ray.wait(list(self.running), num_returns=len(self.running), timeout=900)


def write_probe(folder, node, text):
    """On one node (a Ray task): write `text` to the probe file of `node` in `folder`."""
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, PROBE.format(node=node)), "w") as f:
        f.write(text)


def nodes_not_seeing(ray, folder):
    """The host names of the live Ray nodes on which `folder` is not the driver's `folder`: a
    task pinned to each node writes a probe file there, which the driver then reads."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    text = f"{socket.gethostname()} {os.getpid()} {time.time()}"
    nodes = [node for node in ray.nodes() if node["Alive"]]
    probe = ray.remote(num_cpus=0, max_retries=0)(write_probe)
    refs = [probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(
        node["NodeID"], soft=False)).remote(folder, node["NodeID"], text) for node in nodes]
    ray.wait(refs, num_returns=len(refs), timeout=120)  # a node that does not answer: blind
    blind = []
    for node in nodes:
        path = os.path.join(folder, PROBE.format(node=node["NodeID"]))
        try:
            with open(path) as f:
                seen = f.read() == text
            os.remove(path)
        except OSError:
            seen = False
        if not seen:
            blind.append(node.get("NodeManagerHostname") or node["NodeManagerAddress"])
    return blind


def start_ray(ray, address):
    """Start a new Ray instance on this machine (address None), or join the cluster at
    `address`. Without "local", ray.init would join the cluster a stale
    /tmp/ray/ray_current_cluster names (of an earlier `ray start`)."""
    if address is None:
        # Ray starts its workers at nice 15, and a trainer inherits it: beside other work on
        # this machine it would get a fraction of a core. A cluster keeps what `ray start` chose.
        ray.init(address="local", include_dashboard=False, log_to_driver=False,
                 logging_level="warning", _system_config={"worker_niceness": 0})
    else:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 logging_level="warning")


def run_on_ray(trials, total, address, retries, progress_every, say=print, runs_dir="runs"):
    """Run the trials to the end on Ray (a new local instance unless `address`); return {trial:
    reason} of those that failed, or None if SIGINT (Ctrl-C) or SIGTERM stopped the sweep: then
    every running trial saved its state first. On a cluster every node must see runs_dir, where
    the trials write: SweepError (nothing started) if one does not."""
    import ray

    if __name__ != "__main__":  # workers cannot import this module by name: send its code
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    if not ray.is_initialized():
        start_ray(ray, address)
    if address is not None:
        os.makedirs(runs_dir, exist_ok=True)
        blind = nodes_not_seeing(ray, os.path.abspath(runs_dir))
        if blind:
            raise SweepError(f"--runs-dir {runs_dir} is not shared with the Ray node(s) "
                             f"{', '.join(blind)}: mount it at the same path on every node")
    scheduler = Scheduler(ray, retries, Progress(total, total - len(trials)), say)
    if not scheduler.has_gpu and any(trial.gpus for trial in trials):
        say("no GPU in the Ray cluster: the trials run on CPU")
    stop, previous = [], {}
    if threading.current_thread() is threading.main_thread():
        for number in (signal.SIGINT, signal.SIGTERM):
            previous[number] = signal.signal(number, lambda *_: stop.append(True))
    try:
        for trial in sorted(trials, key=lambda trial: -trial.settings["total_steps"]):
            scheduler.submit(trial)  # the longest first: the last trials to end are short ones
        next_report = time.monotonic() + progress_every
        while scheduler.running and not stop:
            ready, _ = ray.wait(list(scheduler.running), num_returns=1, timeout=1)
            for ref in ready:
                scheduler.settle(ref)
            if ready or time.monotonic() >= next_report:
                say(scheduler.progress.line(list(scheduler.running.values())))
                next_report = time.monotonic() + progress_every
        if stop:
            scheduler.stop()
            return None
        return scheduler.failed
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


# ---------------------------------------------------------------------------------------------
# Collecting: the table, the figures, the summary.
# ---------------------------------------------------------------------------------------------


def read_evaluations(trial):
    """The rows of a trial's evaluations.csv (dicts by column name; [] before the first) up to
    its total steps (a longer study's run goes on). Of a finished run, only those it wrote: the
    bytes its summary.json counts (a row added to the file afterwards is not the run's).
    SweepError for a file that is not the trainer's CSV."""
    path = os.path.join(trial.folder, "evaluations.csv")
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return []
    written = read_summary(trial.folder).get("evaluations_bytes")
    if type(written) is int and finished(trial.folder, trial.settings["total_steps"]):
        data = data[:written]
    try:
        reader = csv.DictReader(data.decode().splitlines())
        rows = list(reader)
    except UnicodeDecodeError:
        raise SweepError(f"{path} is not UTF-8 text: it is damaged") from None
    for number, row in enumerate(rows, 2):
        if None in row or None in row.values() or not row.get("step", "").isdigit():
            raise SweepError(f"{path} line {number} is no row of the header's "
                             f"{len(reader.fieldnames)} cells with a whole step: the file is "
                             f"damaged")
    return [row for row in rows if int(row["step"]) <= trial.settings["total_steps"]]


def write_table(sweep, path):
    """One CSV of every trial's evaluations: sweep, variant, seed, then the trainer's columns
    (by name: a column only newer runs have stays empty for the others). Returns the rows."""
    rows = [{"sweep": sweep.name, "variant": trial.variant, "seed": trial.seed, **row}
            for trial in sweep.trials for row in read_evaluations(trial)]
    columns = list(dict.fromkeys(key for row in rows for key in row)) or [
        "sweep", "variant", "seed", *plumbing.EVALUATIONS]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
    return rows


TRIAL_COLUMNS = ("sweep", "variant", "seed", "finished", "step", "resumed_at_steps", "attempts",
                 "last_attempt_minutes", "peak_rss_mb", "learning_steps_per_second")


def trial_record(sweep, trial, done):
    """One row of the trials table: how far the trial got, the steps at which it was resumed
    (from its summary.json), its attempts (sweep.log) and the last attempt's time and memory."""
    summary = read_summary(trial.folder)
    try:
        with open(os.path.join(trial.folder, LOG)) as f:
            attempts = sum(line.startswith("== attempt ") for line in f)
    except OSError:
        attempts = 0
    wall = summary.get("wall_seconds")
    return {"sweep": sweep.name, "variant": trial.variant, "seed": trial.seed,
            "finished": trial in done, "step": summary.get("step", ""),
            "resumed_at_steps": " ".join(map(str, summary.get("resumed_at_steps", []))),
            "attempts": attempts,
            "last_attempt_minutes": "" if wall is None else f"{wall / 60:.1f}",
            "peak_rss_mb": summary.get("peak_rss_mb", ""),
            "learning_steps_per_second": summary.get("learning_steps_per_second", "")}


def write_trials(sweep, done, path):
    """The trials table (TRIAL_COLUMNS) as CSV; returns its rows."""
    rows = [trial_record(sweep, trial, done) for trial in sweep.trials]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, TRIAL_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return rows


def summary_table(sweep, done):
    """Lines of text: per variant, the last evaluation of each finished trial, as the mean over
    seeds (lowest-highest) of each summary column."""
    lines = [f"{sweep.name}: last evaluation of each finished trial, mean (lowest-highest) "
             f"over seeds"]
    header = ["variant", "trials", "step", *sweep.columns]
    table = [header]
    for variant in dict.fromkeys(trial.variant for trial in sweep.trials):
        trials = [trial for trial in sweep.trials if trial.variant == variant]
        last = [rows[-1] for rows in (read_evaluations(t) for t in trials if t in done) if rows]
        cells = [variant, f"{len(last)}/{len(trials)}",
                 "/".join(sorted({row["step"] for row in last}, key=int)) or "-"]
        for column in sweep.columns:
            values = [float(row[column]) for row in last if row.get(column, "") != ""]
            cells.append(f"{sum(values) / len(values):.3g} ({min(values):.3g}-{max(values):.3g})"
                         if values else "-")
        table.append(cells)
    return lines + aligned(table)


def time_to_drive(rows, column, needed):
    """The step of the first evaluation in which `needed` or more episodes drove a full lap
    (column: episodes_with_a_lap or diverse_episodes_with_a_lap); None if none did."""
    return next((int(row["step"]) for row in rows if row.get(column, "") != ""
                 and int(row[column]) >= needed), None)


def evaluations_reaching(rows, column, needed, after):
    """(how many, of how many) evaluations after step `after` had `needed` or more laps."""
    later = [int(row[column]) for row in rows
             if int(row["step"]) > after and row.get(column, "") != ""]
    return sum(value >= needed for value in later), len(later)


def driving_row(variant, starts, column, runs, after):
    """One row of the driving table for (trial, evaluation rows) pairs of one variant."""
    needed = [math.ceil(0.8 * trial.settings["episodes"]) for trial, _ in runs]
    steps = [time_to_drive(rows, column, n) for (_, rows), n in zip(runs, needed)]
    # a seed that never drove counts as later than any that did
    median = statistics.median(math.inf if step is None else step for step in steps)
    reach = [evaluations_reaching(rows, column, n, after) for (_, rows), n in zip(runs, needed)]
    hits, total = sum(h for h, _ in reach), sum(n for _, n in reach)
    per_seed = ", ".join("never" if step is None else f"{step:,}" for step in steps)
    return [variant, starts,
            f"{'never' if math.isinf(median) else f'{median:,.0f}'} ({per_seed})",
            f"{hits}/{total} (" + ", ".join(f"{h}/{n}" for h, n in reach) + ")",
            ", ".join(f"{rows[-1][column]}/{trial.settings['episodes']}" for trial, rows in runs)]


def driving_table(sweep, done, after=100_000):
    """Lines of text: per variant and starts, each finished trial's time to drive (steps to the
    first evaluation with a full lap in 80% of its episodes), the evaluations after `after`
    that reach 80%, and the laps of its last evaluation."""
    table = [["variant", "starts", "time to drive: median (per seed)",
              f"after {after:,}: >= 80%", "last: episodes with a lap"]]
    for variant in dict.fromkeys(trial.variant for trial in sweep.trials):
        runs = [(t, read_evaluations(t)) for t in sweep.trials
                if t.variant == variant and t in done]
        for starts, column in (("diverse", "diverse_episodes_with_a_lap"),
                               ("line", "episodes_with_a_lap")):
            have = [(t, rows) for t, rows in runs if rows and rows[-1].get(column, "") != ""]
            if have:
                table.append(driving_row(variant, starts, column, have, after))
    return [f"{sweep.name}: time to drive = first evaluation with a full lap in >= 80% of its "
            f"episodes; per seed, finished trials", *aligned(table)]


def aligned(table):
    """Rows of cells as lines of text, each column as wide as its widest cell."""
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    return ["  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip()
            for row in table]


def draw_figure(sweep, figure, out_dir, done):
    """Draw one [[figures]] entry with plot_runs.py (groups) or eval_checkpoints.py
    (evaluations); a string saying why not where it cannot be drawn yet."""
    out = os.path.join(out_dir, figure["out"])
    variants = (list(figure["groups"].values()) if "groups" in figure
                else figure["evaluations"])
    trials = [trial for trial in sweep.trials if trial.variant in variants]
    waiting = [trial.name for trial in trials if trial not in done]
    if waiting:
        return f"{out} not drawn: {len(waiting)} of its trials have not finished"
    try:
        if "evaluations" in figure:
            import eval_checkpoints

            eval_checkpoints.main(["--rows", *[os.path.join(trial.folder, "evaluations.csv")
                                               for trial in trials], "--plot", out])
        else:
            argv = ["--out", out, "--metric", figure.get("metric", "rolling_reward")]
            for key in ("until", "smooth", "window", "title"):
                if key in figure:
                    argv += [f"--{key}", str(figure[key])]
            for label, variant in figure["groups"].items():
                # the glob must find exactly this sweep's seeds (a shared folder may hold more)
                pattern = os.path.join(sweep.runs_folder, glob.escape(variant) + "_s[0-9]*")
                mine = {trial.folder for trial in trials if trial.variant == variant}
                if set(glob.glob(pattern)) != mine:
                    return (f"{out} not drawn: {pattern} also matches run folders of other "
                            f"seeds; draw it with plot_runs.py")
                argv += ["--group", label, pattern]
            import plot_runs

            plot_runs.main(argv)
    except ImportError as error:
        return f"{out} not drawn: {error} (figures need the `plots` extra)"
    except SystemExit:  # the script's own argparse error, printed above
        return f"{out} not drawn"
    except ValueError as error:
        return f"{out} not drawn: {error}"
    return None


def collect(sweeps, out_dir, say=print):
    """For each sweep: the evaluations and trials tables, the figures, the summary tables."""
    for sweep in sweeps:
        done = {trial for trial in sweep.trials
                if finished(trial.folder, trial.settings["total_steps"])}
        folder = out_dir or sweep.runs_folder
        table = os.path.join(folder, f"{sweep.name}_evaluations.csv")
        rows = write_table(sweep, table)
        say(f"wrote {table} ({len(rows)} evaluations of {len(sweep.trials)} trials)")
        trials = write_trials(sweep, done, os.path.join(folder, f"{sweep.name}_trials.csv"))
        resumed = [f"{row['variant']}_s{row['seed']} at {row['resumed_at_steps']}"
                   for row in trials if row["resumed_at_steps"]]
        say(f"{sweep.name}: resumed trials (steps): {', '.join(resumed) or 'none'}")
        for figure in sweep.figures:
            why_not = draw_figure(sweep, figure, folder, done)
            if why_not:
                say(why_not)
        for line in [*summary_table(sweep, done), *driving_table(sweep, done),
                     *heldout_report(sweep, done, folder)]:
            say(line)


def heldout_report(sweep, done, folder):
    """study_report's held-out scores with rliable's interval estimates of the finished trials,
    peers' runs and the compared runs of an earlier study: <name>_heldout.csv, <name>_rliable.png
    and the table's lines."""
    groups = {}
    total_steps = max(trial.settings["total_steps"] for trial in sweep.trials)
    runs = [(trial.variant, trial.folder, trial.settings) for trial in sweep.trials
            if trial in done]
    try:
        import study_report

        # a peer's run counts once it has been scored at the sweep's last step
        runs += [(os.path.basename(peer).rsplit("_s", 1)[0], peer, None) for peer in sweep.peers
                 if read_summary(peer).get("step", 0) >= total_steps or os.path.isfile(
                     study_report.heldout_path(peer, f"step_{total_steps}"))]

        for variant, run, settings in runs:
            groups.setdefault(variant, []).append({"run": os.path.basename(run),
                                                   **study_report.run_scores(run, total_steps,
                                                                             settings)})
        if not groups:
            return []
        variants = [trial.variant for trial in sweep.trials]  # in the study file's order
        peers = [name for name in groups if name not in variants]
        groups.update(sweep.compared)  # the first compared variant is the default's arm
        against = [*sweep.compared, *peers] if sweep.compared else [variants[0], *peers]
        return [f"{sweep.name}: held-out scores at step {total_steps:,}",
                *study_report.write_outputs(groups, os.path.join(folder, sweep.name),
                                            against=against)]
    except ImportError as error:
        return [f"{sweep.name}: no held-out report: {error} (it needs the `plots` extra)"]


# ---------------------------------------------------------------------------------------------
# The command.
# ---------------------------------------------------------------------------------------------


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweeps", nargs="+", metavar="SWEEP.toml", help="sweep files")
    parser.add_argument("--runs-dir", default="runs",
                        help="the folder of the sweeps' run folders; on a cluster it must be on "
                             "storage every node sees, at the same path (default: runs)")
    parser.add_argument("--out", default="",
                        help="folder of the tables and figures (default: each sweep's folder of "
                             "runs)")
    parser.add_argument("--address", default=None,
                        help="a running Ray cluster (`ray start --head`): its address or auto; "
                             "every node must see --runs-dir (checked at start); default: a new "
                             "Ray instance on this machine")
    parser.add_argument("--retries", type=int, default=3,
                        help="attempts after the first before a trial is reported failed")
    parser.add_argument("--progress-every", type=float, default=60,
                        help="seconds between progress lines")
    parser.add_argument("--dry-run", action="store_true",
                        help="print each trial's state and command, run nothing")
    parser.add_argument("--report", action="store_true",
                        help="write the tables and figures of the trials finished so far, run "
                             "nothing")
    args = parser.parse_args(argv)
    if args.retries < 0 or args.progress_every <= 0:
        parser.error("--retries must be >= 0 and --progress-every > 0")
    if args.dry_run and args.report:
        parser.error("--dry-run and --report: choose one")
    try:
        sweeps = [load_sweep(path, args.runs_dir) for path in args.sweeps]
        trials = distinct_trials(sweeps)
    except SweepError as error:
        print(f"sweep.py: error: {error}", file=sys.stderr)
        return 2
    todo = [trial for trial in trials if not finished(trial.folder, trial.settings["total_steps"])]
    print(f"{len(trials)} trials: {len(trials) - len(todo)} finished, {len(todo)} "
          f"{'not finished' if args.report else 'to run'}", flush=True)
    if args.dry_run:
        for trial in trials:
            state = ("finished" if trial not in todo else
                     "resumes" if resume_file(trial.folder) else "starts")
            command = trainer_command(trial.folder, trial.flags, trial.threads,
                                      "cuda" if trial.gpus else "cpu",
                                      trial.settings["total_steps"])
            print(f"{trial.name} {state}: {shlex.join(command)}")
        return 0
    failed = {}
    if todo and not args.report:
        try:
            failed = run_on_ray(todo, len(trials), args.address, args.retries,
                                args.progress_every, say=lambda text: print(text, flush=True),
                                runs_dir=args.runs_dir)
        except SweepError as error:
            print(f"sweep.py: error: {error}", file=sys.stderr)
            return 2
        if failed is None:
            print("stopped; the same command continues the sweep", flush=True)
            return 130
    try:
        collect(sweeps, args.out, say=lambda text: print(text, flush=True))
    except SweepError as error:  # a damaged evaluations.csv
        print(f"sweep.py: error: {error}", file=sys.stderr)
        return 2
    for trial, reason in failed.items():
        print(f"failed: {trial.name}: {reason}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
