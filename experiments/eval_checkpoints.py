"""Greedy evaluation of every step_<N>.pt of runs: how well the agent drives as it trains.

    python experiments/eval_checkpoints.py runs/default_s1 --episodes 10 --seed 100 \
        --csv results/default_s1_checkpoints.csv --plot results/default_s1.png

The training metrics show exploring episodes (epsilon > 0, and with --train-start random they
start anywhere on the lap); this drives each checkpoint the way `dqn_racer.py --eval` does (from
the start line after --random-start-steps random actions, until a crash or --eval-laps laps) and
prints one row per checkpoint: mean turns completed, episodes with a full lap, laps, crashes.
Extra dqn_racer flags (e.g. --track random --track-seed 7) are passed on to every evaluation.
--plot (needs the `plots` extra, matplotlib) draws turns completed and episodes with a lap
against training steps, one line per run. --rows A.csv B.csv draws (and writes) rows that earlier
--csv runs wrote, or a run's own evaluations.csv (the trainer's evaluations every --eval-every
steps), without evaluating again: several runs' curves in one figure.
"""
import argparse
import contextlib
import csv
import glob
import io
import json
import os
import pathlib
import re
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import dqn_racer  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402

COLUMNS = ("run", "step", "episodes", "mean_turns_completed", "episodes_with_a_lap", "laps",
           "crashes", "car_collisions", "off_road", "laps_driven", "car_collisions_per_lap",
           "mean_speed")


def checkpoints(run_dir):
    """[(step, path)] of a run's step_<N>.pt files, by step; ValueError if there are none."""
    found = []
    for path in glob.glob(os.path.join(run_dir, "step_*.pt")):
        match = re.fullmatch(r"step_(\d+)\.pt", os.path.basename(path))
        if match:
            found.append((int(match.group(1)), path))
    if not found:
        raise ValueError(f"{run_dir!r} has no step_<N>.pt checkpoints")
    return sorted(found)


def evaluate_run(run_dir, flags):
    """One row (dict of COLUMNS) per checkpoint of run_dir, evaluated with dqn_racer --eval."""
    rows = []
    for step, path in checkpoints(run_dir):
        with contextlib.redirect_stdout(io.StringIO()):  # keep only our table on the screen
            total = dqn_racer.main(["--eval", path, *flags])["total"]
        rows.append({"run": run_dir, "step": step, **{key: total[key] for key in COLUMNS[2:]}})
        print("{run} step {step}: turns {mean_turns_completed:.1f}, a lap in "
              "{episodes_with_a_lap}/{episodes}, laps {laps}, crashes {crashes} (cars "
              "{car_collisions}, off road {off_road}; {car_collisions_per_lap:.2f} car "
              "collisions per lap driven), speed {mean_speed:.3f}".format(**rows[-1]), flush=True)
    return rows


def read_rows(path):
    """The rows of a --csv file, numbers as numbers (a column an older file lacks stays out).
    A run's own evaluations.csv (the trainer's greedy evaluations, plumbing.EVALUATIONS) is
    read too: its run is its folder and its episodes are the run's --episodes."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    if tuple(reader.fieldnames or ()) == plumbing.EVALUATIONS:
        run = os.path.dirname(path) or "."
        config = os.path.join(run, "config.json")
        if not os.path.isfile(config):
            raise ValueError(f"{path!r} is a run's evaluations.csv, but {config!r} (its number "
                             f"of episodes) is missing: read it in its run folder")
        with open(config) as f:
            episodes = json.load(f)["episodes"]
        rows = [{"run": run, "episodes": episodes, **{key: row[key] for key in COLUMNS if key in row}}
                for row in rows]
    elif not rows or set(rows[0]) - set(COLUMNS) or "step" not in rows[0]:
        raise ValueError(f"{path!r} is not a CSV written by eval_checkpoints.py --csv "
                         f"or a run's evaluations.csv")
    return [{key: value if key == "run" else number(value) for key, value in row.items()
             if value != ""} for row in rows]


def number(value):
    """An int where the text is one (steps, counts), else a float."""
    try:
        return int(value)
    except ValueError:
        return float(value)


def plot(rows, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (turns_ax, laps_ax) = plt.subplots(1, 2, figsize=(10, 3.8))
    for run in dict.fromkeys(row["run"] for row in rows):
        mine = [row for row in rows if row["run"] == run]
        steps = [row["step"] for row in mine]
        label = os.path.basename(os.path.normpath(run))
        turns_ax.plot(steps, [row["mean_turns_completed"] for row in mine], "o-", label=label)
        laps_ax.plot(steps, [row["episodes_with_a_lap"] / row["episodes"] for row in mine], "o-",
                     label=label)
    turns_ax.set_ylabel("turns completed per episode (mean)")
    laps_ax.set_ylabel("share of episodes with a full lap")
    laps_ax.set_ylim(-0.05, 1.05)
    for ax in (turns_ax, laps_ax):
        ax.xaxis.set_major_formatter(lambda steps, _: f"{steps / 1000:.0f}k")
        ax.set_xlabel("agent steps of training")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("greedy evaluation of the checkpoints (from the start line, random first actions)")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="*", help="run folders holding step_<N>.pt checkpoints")
    parser.add_argument("--rows", nargs="+", default=[], metavar="CSV",
                        help="instead of evaluating, take the rows of these earlier --csv files "
                        "or runs' evaluations.csv")
    parser.add_argument("--csv", default="", help="write the rows to this CSV file")
    parser.add_argument("--plot", default="", help="write a PNG of the rows (needs matplotlib)")
    args, flags = parser.parse_known_args(argv)
    if bool(args.runs) == bool(args.rows):
        parser.error("give either run folders to evaluate or --rows CSV files (one of them)")
    try:
        if args.rows:
            rows = [row for path in args.rows for row in read_rows(path)]
        else:
            rows = [row for run in args.runs for row in evaluate_run(run, flags)]
    except ValueError as error:
        parser.error(str(error))
    if args.csv:
        os.makedirs(os.path.dirname(os.path.abspath(args.csv)), exist_ok=True)
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, COLUMNS, restval="")
            writer.writeheader()
            writer.writerows(rows)
    if args.plot:
        plot(rows, args.plot)
    return rows


if __name__ == "__main__":
    main()
