"""The plumbing of dqn_racer.py: everything a training run needs that is not the algorithm.

You do not need this file to understand DQN. It holds:
- settings: the command line (one flag per field of dqn_racer.Args, `--preset paper`), checks
  of every value (one line naming the flag, exit code 2, before any long work);
- run files: weights (.pt) and the resume file, in formats that cannot run code when loaded
  (tensors and plain values, read with torch.load(weights_only=True); the replay's frames as a
  raw .npy array), each with a format version and a SHA-256 checksum checked on load;
- the run folder runs/<name>/: config.json, metrics.csv and evaluations.csv (appended, never
  rewritten), TensorBoard, checkpoints, summary.json; SIGINT and SIGTERM save, then exit;
- evaluation output: a line per episode, the totals, the JSON summary and the annotated GIF.

    python trainer_plumbing.py upgrade OLD.pt NEW.pt   # re-save a weights file of an older version
"""
import argparse
import collections
import csv
import dataclasses
import hashlib
import json
import math
import os
import random
import re
import shutil
import signal
import sys
import threading
import time


def interrupted_while_starting(number, frame):
    """SIGINT in the seconds numpy and torch take to load: one line and exit 130, no traceback."""
    print("interrupted by SIGINT while starting; nothing was saved", file=sys.stderr)
    raise SystemExit(130)  # as EXIT_CODES below: 128 + SIGINT


# dqn_racer.py imports this module first; a program with its own SIGINT handler keeps it
STARTING = (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler)
if STARTING:
    signal.signal(signal.SIGINT, interrupted_while_starting)
import numpy as np  # noqa: E402
import torch  # noqa: E402
if STARTING:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# Settings a checkpoint's network depends on; evaluation and --resume must agree with them.
NETWORK_KEYS = ("action_set", "obs_mode", "obs_size", "history", "dueling")
# Network settings added since checkpoints were first shipped, with the value those meant.
ADDED_NETWORK_KEYS = {"dueling": False}
# The world a run trained in (and the silent bug it had): --eval uses them too unless given.
WORLD_KEYS = ("track", "track_seed", "traffic", "sprites", "x_bound", "bug", "mystery_seed")
# Settings that may change when a run is resumed.
RESUMABLE_KEYS = ("resume", "total_steps", "device", "threads", "checkpoint_every", "tensorboard")
# Settings that Args gained after runs had started, each with the value that reproduces how a
# run without it trained: such a run resumes with that value (saved_settings).
ADDED_SETTINGS = {"target_tau": 0.0, "adam_eps": 1e-8, "n_step": 1, "augment": "none",
                  "lr_decay_start": 0, **ADDED_NETWORK_KEYS}
FORMAT_VERSION = 2  # of the weights and resume files; version 1 (pickle) is refused
EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}  # 128 + the signal number, as shells report it

# ---------------------------------------------------------------------------------------------
# The paper's settings: `--preset paper` sets each of them; the table is printed by --help and
# is the implementation-details list of tutorial.md section 11.
# (setting, the paper's value, why our default differs, where the evidence is)
# ---------------------------------------------------------------------------------------------

RESULTS = "results/README.md"
ARCHIVE = "results/archive.md"  # superseded studies
LESSON = "tutorial.md#16-making-it-drive-what-mattered"
PAPER_SETTINGS = (
    ("optimizer", "rmsprop", "Adam's best weights drove full laps on more seeds within 150k steps",
     f"{ARCHIVE}#adam-instead-of-rmsprop-the-default-run-three-seeds"),
    ("rms_momentum", 0.95, "same value (used by RMSProp only)", "paper, Methods"),
    ("rms_alpha", 0.95, "same value (used by RMSProp only)", "original_game.md B8"),
    ("rms_eps", 0.1, "same damping: TensorFlow's 0.01 inside the square root is about torch's 0.1 "
     "outside it", f"{ARCHIVE}#rmsprop-damping-eps-01-against-001-three-seeds"),
    ("learning_rate", 1e-4, "same value (the paper's best, Figures 7 and 8)",
     f"{RESULTS}#figures-7-and-8-learning-rates-1e-3-1e-4-1e-5"),
    ("replay_size", 300_000, "100k RGB frames are 2.1 GB: a run fits in 4 GB of memory",
     "BENCHMARKS.md"),
    ("learning_starts", 50_000, "learning from step 5,000 with epsilon over 25,000 steps drove "
     "sooner on 4 of 5 seeds (median 100k against 130k) with better final weights",
     f"{ARCHIVE}#learning-sooner-on-five-seeds"),
    ("eps_start", 1.0, "same value", "original_game.md B8"),
    ("eps_end", 0.1, "greedier at the end: exploring at 0.1 ends most episodes within a few "
     "curves", LESSON),
    ("eps_decay_steps", 500_000, "with 500k a 150k-step run explores at 0.73 to its end and the "
     "replay holds little but the first curves; 25k goes with learning from step 5,000",
     f"{ARCHIVE}#learning-sooner-on-five-seeds"),
    ("target_period", 10_000, "counted in gradient updates, as the paper's code (40,000 agent "
     "steps); 250 copies the target about 145 times in 150k steps, 10,000 three times", LESSON),
    ("loss", "paper", "eq. (5) has no 1/2: its gradient jumps from 2 down to 1 where x crosses 1; "
     "Huber's is continuous", "tutorial.md#7-the-loss-eq-5-huber-and-not-quite-huber"),
    ("train_start", "line", "random starts put every curve in the replay from the start",
     f"{ARCHIVE}#mixed-starts---train-start-mixed-seeds-3-and-1"),
    ("x_bound", 0.8, "the paper's code ended an episode where R2's outer lane ends, not at the "
     "road's edge", "original_game.md B11"),
    ("total_steps", 300_000, "150k steps reach full laps on this CPU in about half an hour",
     LESSON),
    ("max_episode_steps", 0, "0 = no limit, as the paper; 5,000 steps cut an endless episode "
     "(truncation bootstraps)", "tutorial.md#2-q-learning-eqs-1-3"),
    ("n_step", 1, "three rewards before the bootstrap, eq. (10): 8/10 diverse laps first at "
     "20k-40k steps on seeds 1-5 (median 30k), one-step targets at 100k-150k (median 130k)",
     f"{RESULTS}#learning-sooner-multi-step-returns-shifts-a-dueling-head"),
    ("lr_decay_start", 0, "the rate falls on a line from step 50,000 to 0 at the end, eq. (13): "
     "final weights lapped from 38, 38, 38, 38, 36 of 40 held-out diverse starts on seeds 1-5 "
     "(a constant rate: 35, 37, 32, 36, 36); 0 keeps it constant",
     f"{RESULTS}#a-learning-rate-that-falls-late-the-default-five-seeds"),
)


def paper_preset():
    return {name: value for name, value, _, _ in PAPER_SETTINGS}


def paper_table(args_class):
    """The implementation-details list: one numbered line per setting of the paper."""
    defaults = args_class()
    lines = []
    for number, (name, paper, why, evidence) in enumerate(PAPER_SETTINGS, 1):
        ours = getattr(defaults, name)
        lines.append(f"{number:2}. --{flag(name)}: paper {paper}, default {ours}. {why} "
                     f"({evidence})")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The command line.
# ---------------------------------------------------------------------------------------------


def flag(name):
    return name.replace("_", "-")


class OneLineParser(argparse.ArgumentParser):
    """Bad input is one line naming the problem (and exit code 2), not the usage screen."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


class PaperPreset(argparse.Action):
    """--preset paper: sets the paper's values where it stands; flags after it override them."""

    def __call__(self, parser, namespace, value, option_string=None):
        setattr(namespace, self.dest, value)
        for name, setting in paper_preset().items():
            setattr(namespace, name, setting)


def build_parser(args_class, add_help=True):
    """An argparse parser with one --flag per field of args_class; bools get --flag / --no-flag."""
    parser = OneLineParser(
        description=(args_class.__doc__ or "").split("\n\n")[0], add_help=add_help,
        argument_default=argparse.SUPPRESS, formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="--preset paper sets these values of the paper (flags after it override them):\n"
               + paper_table(args_class))
    for f in dataclasses.fields(args_class):
        help_text = f"{f.metadata['help']} (default: {f.default})"
        if f.type is bool:
            parser.add_argument("--" + flag(f.name), action=argparse.BooleanOptionalAction,
                                help=help_text)
        elif f.name == "preset":
            parser.add_argument("--preset", action=PaperPreset, choices=f.metadata["choices"],
                                help=help_text)
        else:
            parser.add_argument("--" + flag(f.name), type=f.type, choices=f.metadata["choices"],
                                help=help_text,
                                metavar=f.name.upper() if f.metadata["choices"] is None else None)
    return parser


def parse_settings(args_class, make_network, argv=None):
    """Parse and check the command line: (args, weights of --eval or None). Bad input: one line
    naming the flag or file, exit code 2, before any long work starts."""
    parser = build_parser(args_class)
    given = vars(parser.parse_args(argv))
    args, weights = args_class(**given), None
    try:
        validate(args)
        if args.eval and args.resume:
            raise ValueError("--eval and --resume exclude each other: evaluate a checkpoint or "
                             "continue a run, not both")
        if args.eval:
            weights, saved = load_weights(args.eval)
            world = {key: value for key, value in saved.get("args", {}).items()
                     if key in WORLD_KEYS and key not in given}
            network = {key: saved[key] for key in NETWORK_KEYS}
            args = checked_args(args_class, {**dataclasses.asdict(args), **world, **network},
                                f"checkpoint {args.eval!r} holds settings that cannot be used")
            check_compatible(saved, given, f"checkpoint {args.eval!r}")
            check_weights_fit(make_network, args, weights, args.eval)
        elif args.resume:
            args = resume_args(args_class, args, given)
        check_memory(args)
        check_outputs(args)
    except ValueError as error:
        parser.error(str(error))
    return args, weights


def validate(args):
    """Raise ValueError naming the first bad setting and its allowed range."""
    import sim.rewards
    from sim.track import TRACK_NAMES

    for f in dataclasses.fields(args):
        value, name = getattr(args, f.name), "--" + flag(f.name)
        if type(value) is not f.type and not (f.type is float and type(value) is int):
            raise ValueError(f"{name} must be of type {f.type.__name__}, got {value!r}")
        choices, above = f.metadata.get("choices"), f.metadata.get("above")
        low, high = f.metadata.get("minimum"), f.metadata.get("maximum")
        # argparse checks choices too, Args(...) in code does not
        if choices is not None and value not in choices:
            raise ValueError(f"{name} {value!r} is unknown; choose one of {choices}")
        # nan passes every comparison below, inf most of them
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value}")
        if low is not None and high is not None and not low <= value <= high:
            raise ValueError(f"{name} must be in [{low}, {high}], got {value}")
        if above is not None and value <= above:
            raise ValueError(f"{name} must be > {above}, got {value}")
        if low is not None and value < low:
            raise ValueError(f"{name} must be >= {low}, got {value}")
    if args.track not in TRACK_NAMES:
        raise ValueError(f"--track {args.track!r} is unknown; choose one of {list(TRACK_NAMES)}")
    if args.reward not in sim.rewards.REWARDS:
        raise ValueError(f"--reward {args.reward!r} is unknown; choose one of "
                         f"{sorted(sim.rewards.REWARDS)}")
    # numpy and Python seed with 32-bit integers; evaluation episodes use seed + episode
    for name in ("seed", "eval_seed"):
        if getattr(args, name) + args.episodes > 2**32:
            raise ValueError(f"--{flag(name)} must be below 2**32 - --episodes "
                             f"({2**32 - args.episodes}), got {getattr(args, name)}")
    if args.replay_size < args.history + 2:  # a transition's frames and an episode's first
        raise ValueError(f"--replay-size must be >= {args.history + 2} (--history + 2), got "
                         f"{args.replay_size}")
    if args.batch_size > args.replay_size:
        raise ValueError(f"--batch-size {args.batch_size} is larger than --replay-size "
                         f"{args.replay_size}")
    if args.learning_starts < args.batch_size:
        raise ValueError(f"--learning-starts must be >= --batch-size ({args.batch_size}) so the "
                         f"first minibatch can be drawn, got {args.learning_starts}")
    if args.double and args.double_bug:
        raise ValueError("--double and --double-bug exclude each other: use --no-double "
                         "--double-bug for the original project's target")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available")
    if args.prioritized:
        try:
            import replay_ext  # noqa: F401 (the compiled heap, optional in setup.py)
        except ImportError as error:
            raise ValueError(f"--prioritized: {error}") from None
    if args.tensorboard:
        try:
            from torch.utils import tensorboard  # noqa: F401 (binds no local 'torch')
        except ImportError:
            raise ValueError("--tensorboard needs the tensorboard package "
                             "(pip install tensorboard)") from None


def gib(n_bytes):
    return f"{n_bytes / 2**30:,.1f} GiB"


def machine_memory():
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not on Linux or macOS
        return None


def check_memory(args):
    """Refuse, before allocating, a replay or a network larger than this machine's memory."""
    channels = 3 if args.obs_mode == "rgb" else 1
    frame = args.obs_size * args.obs_size * channels
    side = ((args.obs_size - 8) // 4 + 1 - 4) // 2 + 1 - 2  # as QNetwork computes it
    parameters = 64 * side * side * 512
    # online and target net, two optimizer moments, gradients: 5 float32 copies
    need = 5 * 4 * parameters + (0 if args.eval else args.replay_size * frame)
    memory = machine_memory()
    if memory is not None and need > memory:
        what = "the network" if args.eval else "the replay and the network"
        raise ValueError(f"--replay-size {args.replay_size} with --obs-size {args.obs_size} "
                         f"needs about {gib(need)} for {what}; this machine has {gib(memory)}")


def check_outputs(args):
    """Output paths are checked before the long work that would write them."""
    for name in ("json", "gif"):
        path = getattr(args, name)
        folder = os.path.dirname(os.path.abspath(path)) if path else None
        if folder and not os.path.isdir(folder):
            raise ValueError(f"--{name} {path!r}: the folder {folder!r} does not exist")
        if folder and not os.access(folder, os.W_OK):
            raise ValueError(f"--{name} {path!r}: the folder {folder!r} is not writable")
        if path and os.path.isdir(path):
            raise ValueError(f"--{name} {path!r} is a folder; name a file in it")
    if args.gif and not args.gif.lower().endswith(".gif"):
        raise ValueError(f"--gif {args.gif!r} must end in .gif")
    if args.eval or args.resume:
        return
    if not args.runs_dir or os.path.exists(args.runs_dir) and not os.path.isdir(args.runs_dir):
        raise ValueError(f"--runs-dir {args.runs_dir!r} is not a folder ('.' is this one)")
    if args.run_name and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,254}", args.run_name):
        raise ValueError(f"--run-name must be a plain folder name of at most 255 letters, "
                         f"digits, '.', '_', '-' (no path), got {args.run_name!r:.60}")
    existing = args.runs_dir
    while not os.path.isdir(existing):
        existing = os.path.dirname(os.path.abspath(existing))
    frames = args.replay_size * args.obs_size ** 2 * (3 if args.obs_mode == "rgb" else 1)
    free = shutil.disk_usage(existing).free
    if 2 * frames > free:  # a new resume file is complete before the old one is removed
        raise ValueError(f"--runs-dir {args.runs_dir!r}: a run with --replay-size "
                         f"{args.replay_size} writes up to {gib(2 * frames)} of resume files; "
                         f"{gib(free)} are free there")


def check_compatible(saved, given, what):
    """ValueError if a flag given on the command line contradicts the saved settings."""
    for key in NETWORK_KEYS:
        if key in given and given[key] != saved[key]:
            raise ValueError(f"{what} was trained with --{flag(key)} {saved[key]}, "
                             f"but --{flag(key)} {given[key]} was given")


def resume_args(args_class, args, given):
    """The settings of the run to resume; only RESUMABLE_KEYS may differ from its config.json."""
    config_path = os.path.join(args.resume, "config.json")
    if not os.path.isfile(config_path):
        raise ValueError(f"--resume {args.resume!r}: no run there (config.json is missing)")
    saved = saved_settings(read_json(config_path), config_path)
    differ = sorted(set(saved) ^ {f.name for f in dataclasses.fields(args_class)})
    if differ:
        raise ValueError(f"--resume {args.resume!r}: its config.json comes from another version "
                         f"of dqn_racer.py (settings {differ} differ); start a new run")
    resumed = {**saved, **{key: given[key] for key in RESUMABLE_KEYS if key in given}}
    args = checked_args(args_class, resumed, f"--resume {args.resume!r}: its config.json holds "
                        f"settings that cannot be used")
    for key, value in given.items():
        if key not in RESUMABLE_KEYS and value != saved[key]:
            raise ValueError(f"--resume: the run was started with --{flag(key)} "
                             f"{saved[key]}; it cannot change to {value}")
    if os.path.isfile(os.path.join(args.resume, "resume.state")):
        raise ValueError(f"--resume {args.resume!r}: resume.state is the old pickle format, which "
                         f"can run code when loaded and is no longer read; start a new run")
    return args


def saved_settings(config, path="config.json"):
    """A run's config.json as today's settings: those added since it started get ADDED_SETTINGS."""
    if not isinstance(config, dict):
        raise RunFileError(f"{path} holds {type(config).__name__}, not a run's settings")
    return {**ADDED_SETTINGS, **config}


def checked_args(args_class, values, what):
    """args_class(**values) checked as the command line is; else a RunFileError led by `what`."""
    try:
        args = args_class(**values)
        validate(args)
    except ValueError as error:
        raise RunFileError(f"{what}: {error}") from None
    return args


def read_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as error:
        raise RunFileError(f"{path} cannot be read: {first_line(error)}") from None


def first_line(error):
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


# ---------------------------------------------------------------------------------------------
# The silent-bug lab (tutorial.md section 14): the original project's bugs, switched back on by
# patching the trainer module for the length of a run. `--bug NAME` names one (for teachers and
# `pytest --bug NAME`); `--bug mystery` picks one from --mystery-seed without naming it, and the
# run's config.json records only "mystery" and the seed (exercises/mystery_lab.md).
# ---------------------------------------------------------------------------------------------


def double_dqn_on_s(trainer):
    """original_game.md B7: the Double DQN target takes the online argmax on s instead of s'.
    `learn` takes the trainer's own --double-bug path (the online Q on s chooses a*)."""
    learn = trainer.learn

    def learn_with_target_on_s(q_net, target_net, optimizer, batch, args, device):
        if args.double:  # only where eq. (4) was asked for; plain DQN stays plain
            args = dataclasses.replace(args, double=False, double_bug=True)
        return learn(q_net, target_net, optimizer, batch, args, device)

    return {"learn": learn_with_target_on_s}


def paper_loss_as_huber(trainer):
    """original_game.md B7: the "Huber" loss is the paper's min(|x|, x^2), with no 1/2."""
    return {"huber_loss": trainer.paper_loss}


def unclamped_epsilon(trainer):
    """original_game.md B16.3: epsilon falls linearly forever (below 0 after 1.1 schedules)."""
    def linear_epsilon(step, start, end, decay_steps):
        return start + (end - start) * step / decay_steps

    return {"linear_epsilon": linear_epsilon}


def raw_pixels(trainer):
    """original_game.md B16.5: the network is fed raw 0-255 pixels (no division by 255)."""
    def forward(self, states):
        return self.head(self.features(states.permute(0, 3, 1, 2).float()))

    return {"QNetwork.forward": forward}


SILENT_BUGS = {"double-dqn-on-s": double_dqn_on_s, "paper-loss": paper_loss_as_huber,
               "unclamped-epsilon": unclamped_epsilon, "raw-pixels": raw_pixels}


def mystery_bug(mystery_seed):
    """The bug --bug mystery switches on for this seed. Each block of eight seeds (0-7, 8-15,
    ...) holds each of the four bugs twice, shuffled by a hash of the block and the place in
    it: a class given seeds 0-7 meets every bug, and cannot read them off from the order."""
    names = sorted(SILENT_BUGS)
    block, place = divmod(mystery_seed, 2 * len(names))
    shuffled = sorted(range(2 * len(names)), key=lambda i: hashlib.sha256(
        f"dqn-racer mystery {block} {i}".encode()).digest())
    return names[shuffled.index(place) % len(names)]


class silent_bug:
    """Patch the trainer module with args.bug (a name or "mystery") while the block runs; the
    module is put back as it was afterwards."""

    def __init__(self, trainer, args):
        self.trainer, self.saved = trainer, []
        self.name = mystery_bug(args.mystery_seed) if args.bug == "mystery" else args.bug
        self.announce = args.bug == "mystery" and not args.eval

    def __enter__(self):
        if not self.name:
            return self
        for dotted, value in SILENT_BUGS[self.name](self.trainer).items():
            owner, attribute = self.trainer, dotted
            if "." in dotted:
                owner_name, attribute = dotted.split(".")
                owner = getattr(self.trainer, owner_name)
            self.saved.append((owner, attribute, getattr(owner, attribute)))
            setattr(owner, attribute, value)
        if self.announce:
            print("silent-bug lab: one of the original project's bugs is switched on; find out "
                  "which from the run's curves (exercises/mystery_lab.md)")
        return self

    def __exit__(self, *exc):
        for owner, attribute, value in reversed(self.saved):
            setattr(owner, attribute, value)


# ---------------------------------------------------------------------------------------------
# Devices and seeds.
# ---------------------------------------------------------------------------------------------


def select_device(name):
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def seed_everything(seed, device, threads):
    """Seeds python, numpy and torch and asks torch for deterministic kernels."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    # CPU runs are exact; on CUDA an op without a deterministic kernel only warns
    torch.use_deterministic_algorithms(True, warn_only=device.type == "cuda")
    # On a 2-core laptop the env and the network take turns, so torch may use every core; more
    # threads than cores only take turns (--threads 1000 crawled): threads are capped at cores.
    torch.set_num_threads(min(threads, os.cpu_count() or 1) or os.cpu_count() or 1)


def peak_rss_mb():
    """Peak resident memory of this process in MiB (None where the resource module is missing,
    as on Windows)."""
    try:
        import resource
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # bytes on macOS, KiB on Linux
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


# ---------------------------------------------------------------------------------------------
# Safe files: tensors and plain values with a checksum, written atomically.
# ---------------------------------------------------------------------------------------------


class RunFileError(ValueError):
    """A run file or folder that cannot be used: one line naming it, exit code 2."""


def atomic_write(path, write):
    """Call write(file) on a temporary file, then rename it over `path`: a crash mid-write never
    leaves a broken file, and a failed write leaves no temporary file behind. Only a regular file
    (or a new path) is replaced so. A device, a pipe or /dev/stdout is written to as it is; a
    symlink is written through, in place: the link stays, its target gets the content."""
    if os.path.islink(path) or os.path.exists(path) and not os.path.isfile(path):
        with open(path, "wb") as f:
            write(f)
        return
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        if os.path.exists(tmp):
            os.remove(tmp)
        failed = error.__context__  # torch.save reports a failed write (a full disk) so
        if isinstance(error, RuntimeError) and isinstance(failed, OSError):
            raise OSError(failed.errno, failed.strerror, path) from None
        raise


def feed_digest(sha, value):
    """Feed a nest of dicts, lists, tuples, tensors, arrays and plain values to a hash."""
    if isinstance(value, dict):
        sha.update(b"{%d" % len(value))
        for key in sorted(value, key=str):
            feed_digest(sha, key)
            feed_digest(sha, value[key])
    elif isinstance(value, (list, tuple)):
        sha.update(b"[%d" % len(value))
        for item in value:
            feed_digest(sha, item)
    elif isinstance(value, torch.Tensor):
        feed_digest(sha, value.detach().cpu().numpy())
    elif isinstance(value, np.ndarray):
        sha.update(f"array{value.dtype.str}{value.shape}".encode())
        sha.update(memoryview(np.ascontiguousarray(value)).cast("B"))
    else:
        sha.update(f"{type(value).__name__}:{value!r};".encode())


def checksum(value):
    """SHA-256 of a run file's content: any flipped byte of a weight or a counter changes it."""
    sha = hashlib.sha256()
    feed_digest(sha, value)
    return sha.hexdigest()


def save_verified(path, kind, content):
    """torch.save of {format, kind, content, sha256}: only tensors and plain values."""
    record = {"format": FORMAT_VERSION, "kind": kind, "content": content,
              "sha256": checksum(content)}
    atomic_write(path, lambda f: torch.save(record, f))


def read_verified(path, kind):
    """The content of a file written by save_verified; ValueError naming the file if it is
    missing, damaged, of another version or kind, or holds anything but tensors and values."""
    if os.path.isdir(path):
        raise RunFileError(f"{kind} {path!r} is a folder, not a file")
    if not os.path.isfile(path):
        raise RunFileError(f"{kind} {path!r} does not exist")
    if os.path.getsize(path) == 0:
        raise RunFileError(f"{kind} {path!r} is empty")
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types here; none may escape as a traceback
        crafted = re.search(r"GLOBAL (\S+)", str(error))
        if crafted:
            raise RunFileError(f"{kind} {path!r} is refused: it asks to load {crafted.group(1)}, "
                               f"which is not a tensor or a plain value (DQN Racer never writes "
                               f"such files)") from None
        raise RunFileError(f"{kind} {path!r} cannot be read: it is damaged or not a DQN Racer "
                           f"file ({type(error).__name__})") from None
    if not isinstance(record, dict) or "format" not in record:
        raise RunFileError(f"{kind} {path!r} has no format version: it was written by an older "
                         f"dqn_racer.py (convert weights with `python trainer_plumbing.py upgrade "
                         f"OLD.pt NEW.pt`)")
    if record["format"] != FORMAT_VERSION or record.get("kind") != kind:
        raise RunFileError(f"{kind} {path!r} is format {record['format']} {record.get('kind')!r}; "
                         f"this dqn_racer.py reads format {FORMAT_VERSION} {kind!r}")
    if checksum(record.get("content")) != record.get("sha256"):
        raise RunFileError(f"{kind} {path!r} is damaged: its checksum does not match its content")
    return record["content"]



DEMOS_COPY = "demonstrations.npz"  # in the run folder: the teacher's episodes it learns from


def load_demonstrations(args, env):
    """The teacher's episodes (sim.recording.Episode) of --demos, each file checked against the
    trainer's env; a resumed run reads the copy its folder keeps, whatever became of the files."""
    from sim.recording import RecordingError, env_settings
    from sim.recording import load_demonstrations as load

    paths = [os.path.join(args.resume, DEMOS_COPY)] if args.resume else args.demos.split(",")
    try:
        return [episode for path in paths for episode in load(path, env_settings(env))]
    except RecordingError as error:
        raise RunFileError(f"--demos: {error}") from None


def network_config(args):
    return {key: getattr(args, key) for key in NETWORK_KEYS}


def save_weights(path, q_net, args, step):
    """A checkpoint for evaluation: the weights plus the config the network was built for."""
    config = {**network_config(args), "step": step, "args": dataclasses.asdict(args)}
    save_verified(path, "checkpoint", {"model": q_net.state_dict(), "config": config})


def load_weights(path):
    """(state_dict, config) from a checkpoint written by save_weights; ValueError if unusable."""
    content = read_verified(path, "checkpoint")
    if not (isinstance(content, dict) and isinstance(content.get("model"), dict)
            and isinstance(content.get("config"), dict)
            and isinstance(content["config"].get("args", {}), dict)
            and all(key in content["config"] for key in NETWORK_KEYS
                    if key not in ADDED_NETWORK_KEYS)):
        raise RunFileError(f"checkpoint {path!r} lacks 'model' weights or a 'config' with "
                         f"{', '.join(NETWORK_KEYS)} (and 'args' a table)")
    if not all(torch.isfinite(weight).all() for weight in content["model"].values()
               if isinstance(weight, torch.Tensor)):
        raise RunFileError(f"checkpoint {path!r} holds weights that are nan or inf: they cannot "
                           f"drive")
    return content["model"], {**ADDED_NETWORK_KEYS, **content["config"]}


def check_weights_fit(make_network, args, weights, path):
    """The checkpoint's weights must be those of the network its config describes."""
    try:
        make_network(network_config(args), torch.device("cpu")).load_state_dict(weights)
    except (RuntimeError, KeyError, TypeError) as error:
        raise RunFileError(f"checkpoint {path!r}: its weights do not fit the network of its "
                           f"config {network_config(args)}: {first_line(error)}") from None


def upgrade_checkpoint(old_path, new_path):
    """Re-save a weights file of format 1 ({"model", "config"}, no checksum) in format 2."""
    try:
        old = torch.load(old_path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise ValueError(f"checkpoint {old_path!r} cannot be read safely: {first_line(error)}"
                         ) from None
    if not (isinstance(old, dict) and "model" in old and "config" in old):
        raise ValueError(f"checkpoint {old_path!r} is not a format-1 weights file")
    save_verified(new_path, "checkpoint", {"model": old["model"], "config": old["config"]})


# ---------------------------------------------------------------------------------------------
# The resume file: resume.pt (nets, optimizer, replay bookkeeping, the heap, RNG states,
# counters, how the current episode began) and replay_frames_<step>.npy (the frames, raw).
# ---------------------------------------------------------------------------------------------

COUNTERS = ("step", "updates", "episode", "episode_reward", "best_score", "episode_seed",
            "resumed_at")
CHUNK = 64 * 2**20  # bytes of frames hashed and copied at a time


def as_tensors(value):
    """numpy arrays -> tensors, recursively (torch.load(weights_only=True) reads tensors)."""
    if isinstance(value, dict):
        return {key: as_tensors(item) for key, item in value.items()}
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.astype(np.int64) if value.dtype == np.uint32 else value)
    return value


def as_arrays(value):
    if isinstance(value, dict):
        return {key: as_arrays(item) for key, item in value.items()}
    return value.numpy() if isinstance(value, torch.Tensor) else value


REPLAY_ARRAYS = ("actions", "rewards", "terminated", "episode_start")


def replay_state(replay):
    """The replay's bookkeeping (not its frames) and its heap, as tensors and plain values."""
    state = {name: torch.from_numpy(getattr(replay, name)) for name in REPLAY_ARRAYS}
    state.update(num_added=replay.num_added, rng=replay.rng.bit_generator.state)
    if hasattr(replay, "heap"):
        state["heap"] = as_tensors(replay.heap.state_dict())
    return state


def restore_replay(replay, state):
    for name in REPLAY_ARRAYS:
        getattr(replay, name)[:] = state[name].numpy()
    replay.num_added, replay.rng.bit_generator.state = state["num_added"], state["rng"]
    if hasattr(replay, "heap"):
        replay.heap = type(replay.heap).from_state_dict(as_arrays(state["heap"]))


def write_frames(path, frames):
    """The replay's frames as a .npy file, written from the array itself (a 2 GB replay is
    never copied); returns the SHA-256 of the frame bytes."""
    sha = hashlib.sha256()

    def write(f):
        np.lib.format.write_array_header_2_0(f, np.lib.format.header_data_from_array_1_0(frames))
        data = memoryview(frames).cast("B")
        for start in range(0, data.nbytes, CHUNK):
            sha.update(data[start:start + CHUNK])
            f.write(data[start:start + CHUNK])

    atomic_write(path, write)
    return sha.hexdigest()


def read_frames_into(path, frames, sha256):
    """Fill `frames` from a file of write_frames, checking its shape and checksum."""
    if not os.path.isfile(path):
        raise RunFileError(f"replay frames {path!r} are missing: the run folder is incomplete")
    sha = hashlib.sha256()
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            header = (np.lib.format.read_array_header_1_0(f) if version == (1, 0)
                      else np.lib.format.read_array_header_2_0(f))
        except ValueError as error:
            raise RunFileError(f"replay frames {path!r} are damaged: {first_line(error)}"
                               ) from None
        if header[0] != frames.shape or header[2] != frames.dtype:
            raise RunFileError(f"replay frames {path!r} hold {header[0]} {header[2]}, the run "
                               f"needs {frames.shape} {frames.dtype}")
        data = memoryview(frames).cast("B")
        for start in range(0, data.nbytes, CHUNK):
            got = f.readinto(data[start:start + CHUNK])
            sha.update(data[start:start + got])
            if got < min(CHUNK, data.nbytes - start):
                raise RunFileError(f"replay frames {path!r} are truncated")
    if sha.hexdigest() != sha256:
        raise RunFileError(f"replay frames {path!r} are damaged: the checksum does not match")


def save_resume(run_dir, state, logs):
    """Everything a stopped run needs to continue exactly, even mid-episode. The env is not
    saved: how the episode began and its actions so far are, and it is replayed on resume. The
    new frames file is complete before resume.pt names it; the old one is removed after."""
    replay = state.replay
    frames_name = f"replay_frames_{state.step}.npy"
    frames_sha = write_frames(os.path.join(run_dir, frames_name), replay.frames[:len(replay)])
    content = resume_content(state, {"file": frames_name, "sha256": frames_sha}, logs)
    save_verified(os.path.join(run_dir, "resume.pt"), "resume file", content)
    for name in os.listdir(run_dir):
        if name.startswith("replay_frames_") and name != frames_name:
            os.remove(os.path.join(run_dir, name))


def resume_content(state, frames, logs):
    numpy_rng = np.random.get_state()
    return {
        **{name: getattr(state, name) for name in COUNTERS},
        "rolling": torch.tensor(list(state.rolling), dtype=torch.float64),
        "episode_losses": torch.tensor(state.episode_losses, dtype=torch.float64),
        "episode_qs": torch.tensor(state.episode_qs, dtype=torch.float64),
        "episode_actions": torch.tensor(state.episode_actions, dtype=torch.int64),
        "episode_rng_state": state.episode_rng_state, "agent_rng": state.rng.bit_generator.state,
        "q_net": state.q_net.state_dict(), "target_net": state.target_net.state_dict(),
        "optimizer": state.optimizer.state_dict(), "replay": replay_state(state.replay),
        "demos": None if state.demos is None else replay_state(state.demos),
        "frames": frames, "python_rng": random.getstate(), "torch_rng": torch.get_rng_state(),
        "numpy_rng": (numpy_rng[0], torch.from_numpy(numpy_rng[1].astype(np.int64)),
                      *numpy_rng[2:]),
        "logs": logs,
    }


def same_form(value, reference):
    """Whether `value` has the keys, types, dtypes and shapes of `reference` (if empty: any)."""
    if isinstance(reference, torch.Tensor):
        return isinstance(value, torch.Tensor) and value.dtype == reference.dtype and (
            value.shape == reference.shape or reference.numel() == 0 and value.dim() == 1)
    if isinstance(reference, dict):  # a state_dict is an OrderedDict
        same = isinstance(value, dict) and (not reference or value.keys() == reference.keys())
        return same and all(same_form(value[key], reference[key]) for key in reference)
    if isinstance(reference, (list, tuple)):
        same = type(value) is type(reference) and (not reference or len(value) == len(reference))
        return same and all(map(same_form, value, reference))
    return type(value) is type(reference)


def check_resume(saved, state, args):
    """ValueError naming what this run cannot use in a resume file: a form, range or setting."""
    reference = resume_content(state, {"file": "", "sha256": ""},
                               dict.fromkeys(("metrics.csv", "evaluations.csv"), (0, "")))
    groups = reference["optimizer"]["param_groups"]  # their keys change with torch's version
    reference["optimizer"] = {"state": {}, "param_groups": [{}] * len(groups)}
    if isinstance(saved, dict) and saved.get("episode_seed") is None:
        reference["episode_seed"] = None  # an int in the first episode only
    if not same_form(saved, reference):
        wrong = [key for key in reference
                 if not (isinstance(saved, dict) and same_form(saved.get(key), reference[key]))]
        raise ValueError(f"{', '.join(wrong) or 'its parts'}: not what DQN Racer writes there")
    replay, step, n = saved["replay"], saved["step"], state.n_actions
    if not 0 <= step <= args.total_steps:
        raise ValueError(f"step {step} is not in [0, --total-steps {args.total_steps}]")
    if (min(saved["updates"], saved["episode"], saved["episode_seed"] or 0) < 0
            or replay["num_added"] != step + saved["episode"] + 1):
        raise ValueError("its counters disagree (updates, episode, episode_seed, num_added)")
    actions = torch.cat([replay["actions"], saved["episode_actions"]])
    if ((actions < 0) | (actions >= n)).any():
        raise ValueError(f"replay.actions or episode_actions hold actions outside 0..{n - 1}")
    settings = [(f"the heap's {key}", replay["heap"][key], reference["replay"]["heap"][key])
                for key in ("capacity", "alpha", "batch_size") if "heap" in replay]
    falling = 0 < args.lr_decay_start < step  # then late_learning_rate lies in [0, lr]
    for name, found, value in settings + [
            (f"the optimizer's {key}", group.get(key, value), value)
            for group, fresh in zip(saved["optimizer"]["param_groups"], groups)
            for key, value in fresh.items() if key != "params"]:
        if falling and name == "the optimizer's lr":
            if not (isinstance(found, float) and 0 <= found <= value):
                raise ValueError(f"{name} is {found!r}, the run's falling rate lies in "
                                 f"[0, {value!r}] after step {args.lr_decay_start}")
        elif found != value:
            raise ValueError(f"{name} is {found!r}, the run's settings give {value!r}")


def load_resume(run_dir, state, args):
    """Restore `state` from run_dir/resume.pt, checked first; returns the CSV logs' positions."""
    path = os.path.join(run_dir, "resume.pt")
    saved = read_verified(path, "resume file")
    try:
        check_resume(saved, state, args)
        for name in COUNTERS:
            setattr(state, name, saved[name])
        state.rolling = collections.deque(saved["rolling"].tolist(), maxlen=state.rolling.maxlen)
        state.episode_losses = saved["episode_losses"].tolist()
        state.episode_qs = saved["episode_qs"].tolist()
        state.episode_actions = saved["episode_actions"].tolist()
        state.episode_rng_state = saved["episode_rng_state"]
        state.env.unwrapped.np_random.bit_generator.state = state.episode_rng_state  # its form
        state.rng.bit_generator.state = saved["agent_rng"]
        state.q_net.load_state_dict(saved["q_net"])
        state.target_net.load_state_dict(saved["target_net"])
        state.optimizer.load_state_dict(saved["optimizer"])
        if any(moment.dim() and moment.shape != weight.shape for weight, moments  # unchecked
               in state.optimizer.state.items() for moment in moments.values()):
            raise ValueError("the optimizer holds a moment of another shape than its weight")
        restore_replay(state.replay, saved["replay"])
        if state.demos is not None:  # its frames are the folder's copy of the demonstrations
            restore_replay(state.demos, saved["demos"])
        random.setstate(saved["python_rng"])
        name, key, *rest = saved["numpy_rng"]
        np.random.set_state((name, key.numpy().astype(np.uint32), *rest))
        torch.set_rng_state(saved["torch_rng"])
        frames = saved["frames"]
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as error:
        raise RunFileError(f"resume file {path!r} does not fit this run's settings: "
                           f"{first_line(error)}") from None
    read_frames_into(os.path.join(run_dir, frames["file"]),
                     state.replay.frames[:len(state.replay)], frames["sha256"])
    replay_episode(state)
    return saved["logs"]


def replay_episode(state):
    """Bring a fresh env back to the saved moment: restore np_random as it was when the episode
    began, reset, and repeat the episode's actions (same seed + same actions -> same states)."""
    env = state.env
    if state.episode_seed is None:
        env.unwrapped.np_random.bit_generator.state = state.episode_rng_state
    obs, state.info = env.reset(seed=state.episode_seed, options=state.episode_options())
    state.stack.reset(obs)
    for action in state.episode_actions:
        obs, _, _, _, state.info = env.step(action)
        state.stack.push(obs)
    newest = (state.replay.num_added - 1) % state.replay.capacity
    if not np.array_equal(obs, state.replay.frames[newest]):
        raise RunFileError("--resume: the env did not reproduce the saved episode (is it "
                           "deterministic for a seed and a sequence of actions?)")


# ---------------------------------------------------------------------------------------------
# The run folder: append-only CSV logs, TensorBoard, checkpoints, signals, the summary.
# ---------------------------------------------------------------------------------------------

METRICS = ("step", "episode", "episode_reward", "rolling_reward", "mean_q", "loss", "epsilon",
           "turns_completed", "laps", "steps_per_second")
# evaluations.csv: one row per greedy evaluation during training, the totals of drive_episodes:
# the paper's test (from the line), then the diverse one (diverse_...), which chooses best.pt
LINE_COLUMNS = ("mean_turns_completed", "episodes_with_a_lap", "laps", "crashes",
                "crashes_per_lap", "mean_speed")
DIVERSE_COLUMNS = ("mean_turns_completed", "episodes_with_a_lap", "laps_driven",
                   "crashes_per_lap", "mean_speed")
EVALUATIONS = ("step", *LINE_COLUMNS, *(f"diverse_{name}" for name in DIVERSE_COLUMNS))
DRIVES = "drives"  # in the run folder: drives/step_<N>.gif, the drive of each evaluation
DRIVE_STEPS = 50  # frames of such a drive: 10 s of game time, a few seconds of work


class CsvLog:
    """An append-only CSV file. A resumed run first cuts it back to the bytes the saved state
    had seen (rows logged after that save are logged again, identically); a file that lost or
    changed rows the state had seen is refused."""

    def __init__(self, path, header, saved=None):
        self.path = path
        if saved is None:
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(header)
        else:
            size, sha256 = saved
            with open(path, "rb+") as f:
                kept = f.read(size)
                if len(kept) < size or hashlib.sha256(kept).hexdigest() != sha256:
                    raise RunFileError(f"{path} lost or changed rows that the resume file had "
                                       f"seen; it cannot be continued consistently")
                f.truncate(size)
        self.file = open(path, "a", newline="")
        self.writer = csv.writer(self.file)

    def write(self, row):
        self.writer.writerow(row)
        self.file.flush()  # a row is on disk before the run goes on: a kill loses none

    def position(self):
        """(bytes, SHA-256) of the file so far: what a resume keeps."""
        with open(self.path, "rb") as f:
            data = f.read()
        return len(data), hashlib.sha256(data).hexdigest()

    def close(self):
        self.file.close()


def hold_run_folder(run_dir):
    """The run folder's file `lock`, open and locked (flock) until closed: one writer per run.
    An OS lock ends with its process however that ends, so a killed run leaves none behind."""
    lock = open(os.path.join(run_dir, "lock"), "a")
    try:
        if os.name == "posix":  # elsewhere (Windows) nothing is locked: no second writer refused
            import fcntl
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:  # held (a file system without locks: another OSError, exit 1)
        lock.close()
        raise RunFileError(f"{run_dir} is in use: another process is writing this run") from None
    return lock


def clean_stale_temporary_files(run_dir):
    for name in os.listdir(run_dir):
        if name.endswith(".tmp"):
            os.remove(os.path.join(run_dir, name))


class StopOnSignal:
    """While active, SIGINT (Ctrl-C) and SIGTERM (a scheduler, `timeout`) only record their name;
    the training loop stops between two steps and saves a consistent state."""

    def __init__(self):
        self.received, self.previous = None, {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for number in (signal.SIGINT, signal.SIGTERM):
                self.previous[number] = signal.signal(number, self.handle)
        return self

    def handle(self, number, frame):
        self.received = signal.Signals(number).name

    def __exit__(self, *exc):
        for number, handler in self.previous.items():
            signal.signal(number, handler)


class RunFolder:
    """runs/<name>/ of one training run, held by it alone (`lock`): config.json, metrics.csv,
    evaluations.csv, drives/step_<N>.gif, step_<N>.pt, last.pt, best.pt, resume.pt, summary.json
    and TensorBoard's files.

    Entered, it restores a resumed run into the training state (or starts its first episode);
    left, it saves everything and writes summary.json, also after Ctrl-C, SIGTERM or divergence.
    """

    def __init__(self, args, state):
        self.args, self.state, self.start_clock = args, state, time.perf_counter()
        if args.resume:
            self.dir = args.resume
            self.lock = hold_run_folder(self.dir)
        else:
            name = args.run_name or f"racer_s{args.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
            self.dir = os.path.join(args.runs_dir, name)
            os.makedirs(self.dir, exist_ok=True)
            self.lock = hold_run_folder(self.dir)
            if os.path.exists(os.path.join(self.dir, "config.json")):  # checked once it is ours
                self.lock.close()
                raise RunFileError(f"{self.dir} already holds a run; continue it with --resume "
                                   f"or choose another --run-name")
            self.args = args = dataclasses.replace(args, run_name=name)
            config = json.dumps(dataclasses.asdict(args), indent=2).encode()
            atomic_write(os.path.join(self.dir, "config.json"), lambda f: f.write(config))
        self.stop = StopOnSignal()
        self.diverged = None
        self.summary = None

    @property
    def stop_signal(self):
        return self.stop.received

    def __enter__(self):
        try:
            return self._open()
        except BaseException:  # a refused resume file: free the folder for the next attempt
            self.lock.close()
            raise

    def _open(self):
        args, state = self.args, self.state
        clean_stale_temporary_files(self.dir)
        saved = None
        state.start_episode(seed=args.seed)  # from the beginning; a resumed run is restored over
        if args.resume and os.path.isfile(os.path.join(self.dir, "resume.pt")):
            saved = load_resume(self.dir, state, args)
            state.resumed_at = [*state.resumed_at, state.step]
        if state.demo_episodes and not args.resume:
            from sim.recording import env_settings, save_episodes
            save_episodes(os.path.join(self.dir, DEMOS_COPY), state.demo_episodes,
                          env_settings(state.env))
        self.metrics = CsvLog(os.path.join(self.dir, "metrics.csv"), METRICS,
                              saved and saved["metrics.csv"])
        self.evaluations = CsvLog(os.path.join(self.dir, "evaluations.csv"), EVALUATIONS,
                                  saved and saved["evaluations.csv"])
        self.writer = None
        if args.tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            from torch.utils.tensorboard.summary import hparams

            self.writer = SummaryWriter(self.dir)
            # the settings as hyperparameters, so TensorBoard's HPARAMS view compares runs by
            # the evaluations' scalars; written to this run's file (add_hparams opens a sub-run)
            metrics = {f"eval/{name}": 0.0 for name in EVALUATIONS[1:]}  # names only
            for summary in hparams(dataclasses.asdict(args), metrics):
                self.writer.file_writer.add_summary(summary)
        from tqdm import tqdm
        self.bar = tqdm(total=args.total_steps, initial=state.step, unit="step",
                        dynamic_ncols=True, disable=None)
        self.learning_clock = None  # (wall time, CPU time, step) when learning started
        self.pretrain_seconds = None  # DQfD: from the start to the first step after pre-training
        self.last_clock = (time.perf_counter(), state.step)
        self.stop.__enter__()
        return self

    def progress(self, state):
        """Once per agent step: the progress bar, and the clock of the learning phase."""
        self.bar.update(1)
        if state.step == 1 and self.args.demo_pretrain_steps:
            self.pretrain_seconds = time.perf_counter() - self.start_clock
        if self.learning_clock is None and state.step >= self.args.learning_starts:
            self.learning_clock = (time.perf_counter(), time.process_time(), state.step)

    def log_episode(self, state, epsilon):
        """metrics.csv's row of the episode that just ended (loss and mean Q: averages over the
        episode's updates, empty before learning starts)."""
        def mean(values):
            return round(float(np.mean(values)), 6) if values else ""

        now = time.perf_counter()
        speed = (state.step - self.last_clock[1]) / (now - self.last_clock[0])
        self.last_clock = (now, state.step)
        row = {"step": state.step, "episode": state.episode,
               "episode_reward": round(state.episode_reward, 6),
               "rolling_reward": mean(state.rolling), "mean_q": mean(state.episode_qs),
               "loss": mean(state.episode_losses), "epsilon": round(epsilon, 6),
               "turns_completed": state.info["turns_completed"], "laps": state.info["lap"],
               "steps_per_second": round(speed, 1)}
        self.metrics.write([row[name] for name in METRICS])
        if self.writer is not None:
            for name in METRICS[2:]:
                if row[name] != "":
                    self.writer.add_scalar(f"charts/{name}", row[name], state.step)
        self.bar.set_postfix(eps=f"{epsilon:.3f}", reward=f"{row['rolling_reward']:.3f}",
                             episode=state.episode, refresh=False)

    def log_evaluation(self, state, evaluate):
        """evaluations.csv's row of a greedy evaluation (evaluate() -> the totals of the paper's
        test and the diverse one) and its drive, drives/step_<N>.gif; best.pt keeps the weights
        that drove furthest from diverse starts (training rewards cannot tell: they come with
        exploration and random starts). With TensorBoard, the scalars and the drive as images."""
        totals = evaluate()
        line, diverse = totals["line"], totals["diverse"]
        row = {**{name: line[name] for name in LINE_COLUMNS},
               **{f"diverse_{name}": diverse[name] for name in DIVERSE_COLUMNS}}
        self.evaluations.write([state.step] + [row[name] for name in EVALUATIONS[1:]])
        path = self.write_drive(evaluate, state.step)
        if self.writer is not None:
            for name in EVALUATIONS[1:]:
                self.writer.add_scalar(f"eval/{name}", row[name], state.step)
            self.writer.add_images("eval/drive", drive_frames(path), state.step,
                                   dataformats="NHWC")
        if diverse["laps_driven"] > state.best_score:  # how far it drives from anywhere
            state.best_score = diverse["laps_driven"]
            save_weights(os.path.join(self.dir, "best.pt"), state.q_net, self.args, state.step)

    def write_drive(self, evaluate, step):
        """drives/step_<step>.gif: the evaluation's first diverse episode driven again with its
        Q-values drawn (its first DRIVE_STEPS frames). Its own env and seed: the run is
        unchanged."""
        os.makedirs(os.path.join(self.dir, DRIVES), exist_ok=True)
        path = os.path.join(self.dir, DRIVES, f"step_{step}.gif")
        evaluate(gif=path, gif_steps=DRIVE_STEPS)
        return path

    def save_checkpoint(self, state):
        for name in (f"step_{state.step}.pt", "last.pt"):
            save_weights(os.path.join(self.dir, name), state.q_net, self.args, state.step)
        logs = {"metrics.csv": self.metrics.position(),
                "evaluations.csv": self.evaluations.position()}
        save_resume(self.dir, state, logs)

    def __exit__(self, kind, error, traceback):
        self.bar.close()
        state, loop_end = self.state, (time.perf_counter(), time.process_time())
        if isinstance(error, FloatingPointError):
            self.diverged = str(error)
        elif error is not None:
            self.close()
            return False
        finite = all(torch.isfinite(p).all() for p in state.q_net.parameters())
        if finite and (state.step % self.args.checkpoint_every != 0 or self.diverged):
            self.save_checkpoint(state)
        if finite and not os.path.isfile(os.path.join(self.dir, "best.pt")):
            save_weights(os.path.join(self.dir, "best.pt"), state.q_net, self.args, state.step)
        self.write_summary(state, loop_end)  # a signal meanwhile is recorded: the run is saved
        self.close()
        self.report(finite)
        return True

    def write_summary(self, state, loop_end):
        summary = {"run_dir": self.dir, "step": state.step, "updates": state.updates,
                   "episodes": state.episode, "interrupted": self.stop_signal is not None,
                   "stopped_by": self.stop_signal, "diverged": self.diverged,
                   "resumed_at_steps": state.resumed_at}
        if self.learning_clock is not None:
            steps = state.step - self.learning_clock[2]
            wall, cpu = loop_end[0] - self.learning_clock[0], loop_end[1] - self.learning_clock[1]
            summary["learning_steps_per_second"] = steps / max(wall, 1e-9)
            # CPU seconds of this process: less disturbed than wall time on a shared machine
            summary["learning_steps_per_cpu_second"] = steps / max(cpu, 1e-9)
        summary["wall_seconds"] = time.perf_counter() - self.start_clock
        if self.pretrain_seconds is not None:  # pre-trained in this attempt, from its start
            summary["pretrain_seconds"] = self.pretrain_seconds
        summary["peak_rss_mb"] = peak_rss_mb()
        summary["evaluations_bytes"] = os.path.getsize(self.evaluations.path)  # sweep.py's
        text = json.dumps(summary, indent=2).encode()
        atomic_write(os.path.join(self.dir, "summary.json"), lambda f: f.write(text))
        self.summary = summary

    def close(self):
        self.stop.__exit__()
        self.metrics.close()
        self.evaluations.close()
        if self.writer is not None:
            self.writer.close()
        self.state.env.close()
        self.lock.close()

    def report(self, finite):
        """The run's closing line: what happened, and the command to go on with, in the form
        the run was started (python dqn_racer.py, dqn-racer or python exercises/my_copy.py)."""
        summary = self.summary
        trainer = getattr(sys.modules.get(type(self.state).__module__), "__file__", None)
        command = started_command(sys.argv[0], trainer or "dqn_racer.py", os.getcwd())
        if self.diverged:
            kept = ("saved the last good state" if finite else
                    "the weights are not finite, so the last checkpoint is kept")
            print(f"training diverged at step {summary['step']}: {self.diverged}; {kept} in "
                  f"{self.dir} (try a lower --learning-rate or --max-grad-norm)", file=sys.stderr)
        elif self.stop_signal:
            print(f"interrupted by {self.stop_signal}: saved the run at step {summary['step']}; "
                  f"continue with {command} --resume {self.dir}")
        else:
            rss = summary["peak_rss_mb"]
            memory = "" if rss is None else f", peak memory {rss:.0f} MiB"
            print(f"trained {summary['step']} steps in {summary['wall_seconds'] / 60:.1f} min"
                  f"{memory}; drive it: {command} --eval {os.path.join(self.dir, 'best.pt')}")


def started_command(argv0, trainer_file, cwd):
    """The command that started this run, to be typed again: `dqn-racer` for the console
    command, else `python` and the trainer's file (dqn_racer.py, a student's copy), relative to
    cwd where it lies inside it. argv0 is sys.argv[0]; under pytest it names pytest, not the
    trainer, hence the trainer's own file."""
    if os.path.splitext(os.path.basename(argv0))[0] == "dqn-racer":
        return "dqn-racer"
    try:
        relative = os.path.relpath(trainer_file, cwd)
    except ValueError:  # Windows: another drive
        relative = os.pardir
    return f"python {trainer_file if relative.startswith(os.pardir) else relative}"


def exit_code(summary):
    """0 for a finished run or an evaluation, 130/143 for SIGINT/SIGTERM, 1 for divergence."""
    if summary.get("diverged"):
        return 1
    return EXIT_CODES.get(summary.get("stopped_by"), 0)


class OneLineErrors:
    """A damaged run file or a full disk met during the work: one line and an exit code (2 for
    a file that cannot be used, 1 for the disk), never a traceback."""

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback):
        if isinstance(error, RunFileError):
            print(f"dqn_racer.py: error: {error}", file=sys.stderr)
            raise SystemExit(2)
        if isinstance(error, OSError):
            print(f"dqn_racer.py: error: {error}; the run's previous files are kept",
                  file=sys.stderr)
            raise SystemExit(1)
        if isinstance(error, KeyboardInterrupt):  # before a run takes SIGINT over, or after
            print("dqn_racer.py: interrupted by SIGINT; nothing was saved", file=sys.stderr)
            raise SystemExit(EXIT_CODES["SIGINT"])
        return False


# ---------------------------------------------------------------------------------------------
# Evaluation output.
# ---------------------------------------------------------------------------------------------


def drive_frames(path, count=16):
    """`count` frames of the GIF at `path` spread over it, as one (N, H, W, 3) uint8 array."""
    from PIL import Image, ImageSequence

    with Image.open(path) as gif:
        frames = [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(gif)]
    return np.stack(frames[::max(1, len(frames) // count)][:count])


def annotate(frame, qs, action, action_names):
    """The human view with the Q-values (if the policy has them) and the chosen action written
    on it (for the GIF)."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    top = image.height - 8 - 12 * len(action_names)  # bottom left, clear of the game's HUD
    draw.rectangle((4, top - 4, 170, image.height - 4), fill=(0, 0, 0))
    for i, name in enumerate(action_names):
        mark = ">" if i == action else " "
        value = f": {qs[i]:+.3f}" if qs is not None else ""
        draw.text((8, top + 12 * i), f"{mark} {name}{value}",
                  fill=(255, 255, 0) if i == action else (255, 255, 255))
    return image


def evaluation_start(eval_starts, seed):
    """Reset options of an evaluation episode: the paper's test starts at the line; a diverse
    start is anywhere on the lap, up to 0.5 off centre, at up to 60% of top speed."""
    if eval_starts == "line":
        return {}
    rng = np.random.default_rng([seed, 1])  # its own draws: the env's seed stays the paper's
    return {"start_position": float(rng.random()), "start_x": float(rng.uniform(-0.5, 0.5)),
            "start_speed": float(rng.uniform(0.0, 0.6))}


def episode_result(episode, info, terminated, speeds, lap_times):
    """One evaluation episode; `crash` says what ended it: a car, a roadside sprite, leaving the
    road (|x| > x bound), or nothing (None)."""
    return {"episode": episode, "turns_completed": int(info["turns_completed"]),
            "laps": int(info["lap"]), "crashed": bool(terminated),
            "crash": (info["collision"] or "off_road") if terminated else None,
            "distance": float(info["distance"]), "steps": len(speeds),
            "mean_speed": float(np.mean(speeds)), "lap_times": lap_times}


def print_episode(result):
    print("episode {episode}: turns {turns_completed}, laps {laps}, crash {crash}, "
          "distance {distance:.0f}, mean speed {mean_speed:.3f} of max".format(**result))


def evaluation_summary(args, label, episodes, lap_length, gif_frames, quiet):
    """The totals of drive_episodes, printed unless quiet; written to --json and --gif."""
    total = {"episodes": len(episodes),
             "turns_completed": sum(e["turns_completed"] for e in episodes),
             "mean_turns_completed": float(np.mean([e["turns_completed"] for e in episodes])),
             "laps": sum(e["laps"] for e in episodes),
             "episodes_with_a_lap": sum(e["laps"] >= 1 for e in episodes),
             "crashes": sum(e["crashed"] for e in episodes),
             "car_collisions": sum(e["crash"] == "car" for e in episodes),
             "sprite_collisions": sum(e["crash"] == "sprite" for e in episodes),
             "off_road": sum(e["crash"] == "off_road" for e in episodes),
             "distance": float(sum(e["distance"] for e in episodes)),
             "mean_speed": float(np.mean([e["mean_speed"] for e in episodes]))}
    # per lap length driven: every crash (each ends an episode), and collisions with cars alone
    laps_driven = max(total["distance"], 1.0) / lap_length
    total["laps_driven"] = laps_driven
    total["crashes_per_lap"] = total["crashes"] / laps_driven
    total["car_collisions_per_lap"] = total["car_collisions"] / laps_driven
    if not quiet:
        print("total: turns {turns_completed} (mean {mean_turns_completed:.2f}), laps {laps}, "
              "a full lap in {episodes_with_a_lap}/{episodes} episodes, crashes {crashes}/"
              "{episodes} ({crashes_per_lap:.2f} per lap driven; cars {car_collisions}, sprites "
              "{sprite_collisions}, off road {off_road}), distance {distance:.0f}, mean speed "
              "{mean_speed:.3f} of max".format(**total))
    summary = {"checkpoint": label, "config": network_config(args), "seed": args.seed,
               "eval_starts": args.eval_starts, "random_start_steps": args.random_start_steps,
               "eval_laps": args.eval_laps,
               "track": args.track, "track_seed": args.track_seed, "traffic": args.traffic,
               "sprites": args.sprites, "episodes": episodes, "total": total}
    if args.json:
        text = json.dumps(summary, indent=2).encode()
        atomic_write(args.json, lambda f: f.write(text))
    if args.gif:
        from PIL import Image

        # a palette per frame by octree: a quarter of the time of Pillow's default median cut
        # and smaller files, no visible difference (the game has few colours)
        frames = [frame.quantize(method=Image.Quantize.FASTOCTREE) for frame in gif_frames]
        # one agent step is 0.2 s of game time: 200 ms per frame plays in real time
        atomic_write(args.gif, lambda f: frames[0].save(
            f, format="GIF", save_all=True, append_images=frames[1:], duration=200, loop=0))
    return summary


def main(argv=None):
    parser = argparse.ArgumentParser(description="Maintenance of DQN Racer's run files.")
    commands = parser.add_subparsers(dest="command", required=True)
    upgrade = commands.add_parser("upgrade", help="re-save a format-1 weights file in format 2")
    upgrade.add_argument("old")
    upgrade.add_argument("new")
    options = parser.parse_args(argv)
    try:
        upgrade_checkpoint(options.old, options.new)
    except ValueError as error:
        parser.error(str(error))
    print(f"wrote {options.new} (format {FORMAT_VERSION}, with a checksum)")


if __name__ == "__main__":
    main()
