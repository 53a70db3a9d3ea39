"""Turn run folders into learning-curve figures: the mean over seeds and its spread.

    python experiments/plot_runs.py --out results/fig6_reward.png \
        --group R1 'runs/fig6_r1_s*' --group R2 'runs/fig6_r2_s*'
    python experiments/plot_runs.py --metric loss --out results/fig8_loss.png \
        --group 1e-3 'runs/lr_1e-3_s*' --group 1e-4 'runs/lr_1e-4_s*'

Each --group LABEL GLOB is one curve: the runs (folders with a metrics.csv written by
dqn_racer.py) matching GLOB, usually the same settings with different seeds. Every run's metric
is averaged over its last --smooth episodes and put on a common grid of agent steps (the value
of the latest episode that ended at or before each grid step), then the curve shows the mean
over the group's runs and a band from the lowest to the highest run. --until cuts every run at
one step, so that short runs and the first part of long ones compare at equal steps. The script
also prints, for each group, each run's mean of the metric over the episodes that ended in the
last --window steps before the end. Needs the `plots` extra (matplotlib).

Each --metric is a panel of the figure. Those of the greedy evaluations (mean_speed,
diverse_episodes_with_a_lap, ...) come from evaluations.csv, one unsmoothed point per
evaluation, and GLOB may also match such CSV files kept alone (results/*_evaluations.csv):

    python experiments/plot_runs.py --metric diverse_episodes_with_a_lap diverse_mean_speed \
        --until 200000 --out results/dqfd_v4.png --group demos 'runs/dqfd/demos_s*' \
        --group 'no demos' results/v4_a9_s1_evaluations.csv

    python experiments/plot_runs.py --metric loss --until 6000 --smooth 1 --window 1000 \
        --out first_loss.png --group correct 'runs/lab_correct_s*' \
        --group mystery 'runs/lab_mystery_s*'
    python experiments/plot_runs.py --first-difference runs/lab_correct_s1 runs/lab_mystery_s1

The first shows the first updates alone (learning from step 5,000; one point per episode). The
second needs no matplotlib: it prints where two runs of the same seed part, the first episode
whose row of metrics.csv differs and in which columns (the wall-clock steps_per_second left
out); runs of one seed and settings agree row for row up to the first change their code makes.
"""
import argparse
import csv
import glob
import os
import warnings

import numpy as np

METRICS = ("rolling_reward", "episode_reward", "turns_completed", "loss", "mean_q", "epsilon")
# the greedy evaluations (evaluations.csv, every --eval-every steps): one value per evaluation
EVALUATION_METRICS = ("diverse_episodes_with_a_lap", "diverse_mean_speed",
                      "diverse_mean_turns_completed", "diverse_crashes_per_lap",
                      "episodes_with_a_lap", "mean_speed", "mean_turns_completed")


def read_metric(run_dir, metric, until=None):
    """(steps, values) of one run's metrics.csv, skipping episodes where the metric is empty
    (loss and mean Q are empty before learning starts) and, given `until`, episodes that ended
    after that step."""
    steps, values = [], []
    rows, path = (evaluation_rows(run_dir) if metric in EVALUATION_METRICS
                  else (metrics_rows(run_dir), os.path.join(run_dir, "metrics.csv")))
    for row in rows:
        if metric not in row:
            raise ValueError(f"{path}: no column {metric!r}")
        if row[metric] != "" and (until is None or int(row["step"]) <= until):
            steps.append(int(row["step"]))
            values.append(float(row[metric]))
    return np.array(steps), np.array(values)


def metrics_rows(run_dir):
    """The rows of a run's metrics.csv, without the wall-clock column steps_per_second."""
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.isfile(path):
        raise ValueError(f"{run_dir!r} has no metrics.csv")
    with open(path, newline="") as f:
        return [{k: v for k, v in row.items() if k != "steps_per_second"}
                for row in csv.DictReader(f)]


def evaluation_rows(run):
    """(rows, path) of a run's evaluations.csv; `run` is its folder, or such a CSV kept alone
    (results/*_evaluations.csv of runs whose folders are gone)."""
    path = run if run.endswith(".csv") else os.path.join(run, "evaluations.csv")
    if not os.path.isfile(path):
        raise ValueError(f"{run!r} has no evaluations.csv")
    with open(path, newline="") as f:
        return list(csv.DictReader(f)), path


def on_grid(steps, values, grid):
    """The value of the latest episode ending at or before each grid step (NaN before the
    first one)."""
    index = np.searchsorted(steps, grid, side="right") - 1
    return np.where(index >= 0, values[np.maximum(index, 0)], np.nan)


def trailing_mean(values, window):
    """Mean of the last `window` values at each position (fewer at the start)."""
    sums = np.cumsum(np.concatenate([[0.0], values]))
    starts = np.maximum(np.arange(1, len(values) + 1) - window, 0)
    return (sums[1:] - sums[starts]) / (np.arange(1, len(values) + 1) - starts)


def group_curves(run_dirs, metric, points=200, smooth=1, until=None):
    """(grid, mean, low, high) over the runs, on a grid up to the shortest run's last step
    (at most `until`); each run's per-episode values are first averaged over its last `smooth`
    episodes."""
    series = [read_metric(run_dir, metric, until) for run_dir in run_dirs]
    series = [(s, trailing_mean(v, smooth)) for s, v in series if len(s)]
    if not series:
        raise ValueError(f"no run in {run_dirs} has values of {metric!r}")
    end = min(s[-1] for s, _ in series)
    grid = np.linspace(0, end, points)
    curves = np.stack([on_grid(s, v, grid) for s, v in series])
    with warnings.catch_warnings():  # columns before any run's first value are all NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return grid, np.nanmean(curves, 0), np.nanmin(curves, 0), np.nanmax(curves, 0)


def window_means(run_dirs, metric, window, until=None):
    """(end, means): end is the shortest run's last step (at most `until`); means holds each
    run's mean of the metric over its episodes that ended in (end - window, end]."""
    series = [read_metric(run_dir, metric, until) for run_dir in run_dirs]
    if not all(len(s) for s, _ in series):
        raise ValueError(f"a run in {run_dirs} has no values of {metric!r}")
    end = min(s[-1] for s, _ in series)
    means = []
    for steps, values in series:
        inside = (steps > end - window) & (steps <= end)
        if not inside.any():
            raise ValueError(f"no episode ended in steps {end - window}-{end} of a run in "
                             f"{run_dirs}: use a larger --window")
        means.append(float(values[inside].mean()))
    return end, means


def first_difference(rows_a, rows_b):
    """(number of rows the two runs share, then the first pair of rows that differ and the
    columns in which they do, or None and None where one run's rows begin the other's)."""
    for index, (a, b) in enumerate(zip(rows_a, rows_b)):
        if a != b:
            return index, (a, b), [name for name in a if a[name] != b.get(name)]
    return min(len(rows_a), len(rows_b)), None, None


def describe_first_difference(run_a, run_b):
    rows_a = metrics_rows(run_a)
    shared, pair, columns = first_difference(rows_a, metrics_rows(run_b))
    until = f" (to step {rows_a[shared - 1]['step']})" if shared else ""
    if pair is None:
        return f"{run_a} and {run_b} agree on all of their {shared} common episodes{until}"
    a, b = pair
    parts = ", ".join(f"{name} {a[name]} / {b[name]}" for name in columns)
    return (f"{run_a} and {run_b} agree on their first {shared} episodes{until}; the next "
            f"differs in {parts}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--group", nargs=2, action="append", metavar=("LABEL", "GLOB"),
                        help="a curve: its label and a glob of run folders")
    parser.add_argument("--metric", nargs="+", default=["rolling_reward"],
                        choices=METRICS + EVALUATION_METRICS,
                        help="one panel each; those of evaluations.csv are not smoothed")
    parser.add_argument("--out", help="the PNG to write")
    parser.add_argument("--smooth", type=int, default=20,
                        help="average each run over its last N episodes first")
    parser.add_argument("--until", type=int, default=None,
                        help="cut every run at this agent step")
    parser.add_argument("--window", type=int, default=5000,
                        help="the printed summary averages episodes ending in the last N steps")
    parser.add_argument("--title", default="")
    parser.add_argument("--first-difference", nargs=2, metavar="RUN",
                        help="instead of a figure: where these two runs' metrics.csv part")
    args = parser.parse_args(argv)
    if args.first_difference:
        try:
            print(describe_first_difference(*args.first_difference))
        except ValueError as error:
            parser.error(str(error))
        return
    if not args.group or not args.out:
        parser.error("a figure needs --group (one or more) and --out")
    if args.until is not None and args.until <= 0:
        parser.error(f"--until must be a positive step, got {args.until}")
    if args.window <= 0:
        parser.error(f"--window must be positive, got {args.window}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(args.metric), 1, figsize=(7, 1 + 3 * len(args.metric)),
                             sharex=True, squeeze=False)
    for ax, metric in zip(axes[:, 0], args.metric):
        smooth = 1 if metric in EVALUATION_METRICS else args.smooth
        for label, pattern in args.group:
            run_dirs = sorted(glob.glob(pattern))
            if not run_dirs:
                parser.error(f"--group {label}: no run folder matches {pattern!r}")
            grid, mean, low, high = group_curves(run_dirs, metric, smooth=smooth,
                                                 until=args.until)
            end, means = window_means(run_dirs, metric, args.window, args.until)
            print(f"{label}: {metric} over episodes ending in steps {end - args.window}-{end}: "
                  f"mean {np.mean(means):.3g}, runs " + ", ".join(f"{m:.3g}" for m in means))
            line, = ax.plot(grid, mean, label=f"{label} ({len(run_dirs)} runs)")
            ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.2, lw=0)
        ax.set_ylabel(metric.replace("_", " "))
        ax.legend()
    axes[-1, 0].set_xlabel("agent steps")
    axes[0, 0].set_title(args.title or ", ".join(
        f"{metric.replace('_', ' ')}" + ("" if metric in EVALUATION_METRICS
                                           else f" (last {args.smooth} episodes)")
        for metric in args.metric) + ": mean over runs, band = min-max")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
