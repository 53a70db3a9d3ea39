"""Scores of a study's runs on held-out starts, with interval estimates (rliable), for sweep.py.

    python experiments/study_report.py runs/levers/default_s* runs/levers/nstep3_s* --out results/x

Each run folder (a dqn_racer.py run, or a peer's run written by experiments/sb3_peer.py) is
scored on what chose nothing: its weights at 50,000 and 75,000 steps and its final weights
drive 40 diverse episodes from seeds 200-239 (`--eval-starts diverse`, cached in the folder as
heldout_<label>.json), a lap counting as a success. From its evaluations.csv (10 diverse
episodes from seeds 100-109 every 10,000 steps) come the time to drive, the first evaluation with
a full lap in 8 of 10, and the steadiness after it, the share of the later evaluations at 8/10.

Per variant the scores are summarised the way Agarwal et al. (2021, "Deep RL at the Edge of the
Statistical Precipice") ask for few runs: the interquartile mean (IQM) over runs with a
stratified bootstrap 95% interval, a performance profile (the share of runs scoring above each
tau), and the probability of improvement of each variant's final weights and steadiness over
the first variant's (and the peers'). A run that never drove counts as taking its total steps
plus one evaluation period. rliable, matplotlib: the `plots` extra.
"""
import argparse
import contextlib
import csv
import io
import json
import math
import os
import pathlib
import sys
import warnings

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import dqn_racer  # noqa: E402

HELDOUT_SEED, HELDOUT_EPISODES = 200, 40
SCORED_STEPS = (50_000, 75_000)
DRIVES = 8  # of the 10 evaluation episodes: "it drives"
SCORES = ("laps_50k", "laps_75k", "laps_last", "time_to_drive", "steady")
BOOTSTRAP_REPS = 20_000
# the scores where more is better, compared run against run (time to drive: fewer steps is)
IMPROVED = {"laps_last": "laps more", "steady": "is steadier"}


def heldout_path(folder, label):
    return os.path.join(folder, f"heldout_{label}.json")


def write_heldout(folder, label, step, total):
    """Cache one held-out score (drive_episodes' totals) in the run folder."""
    with open(heldout_path(folder, label), "w") as f:
        json.dump({"step": step, "episodes": total["episodes"],
                   "episodes_with_a_lap": total["episodes_with_a_lap"],
                   "seed": HELDOUT_SEED, "eval_starts": "diverse", "total": total}, f, indent=1)


HELDOUT_FLAGS = ["--eval-starts", "diverse", "--episodes", str(HELDOUT_EPISODES),
                 "--seed", str(HELDOUT_SEED), "--threads", "1"]


def heldout_score(folder, label, checkpoint, step):
    """The share of the 40 held-out diverse episodes with a full lap, from the cache or by
    driving `checkpoint` (a dqn_racer.py weights file); None if the checkpoint is missing."""
    path = heldout_path(folder, label)
    if not os.path.isfile(path):
        if not os.path.isfile(checkpoint):
            return None
        with contextlib.redirect_stdout(io.StringIO()):
            summary = dqn_racer.main(["--eval", checkpoint, *HELDOUT_FLAGS])
        write_heldout(folder, label, step, summary["total"])
    with open(path) as f:
        saved = json.load(f)
    return saved["episodes_with_a_lap"] / saved["episodes"]


def read_evaluations(folder):
    try:
        with open(os.path.join(folder, "evaluations.csv"), newline="") as f:
            return list(csv.DictReader(f))
    except OSError:
        return []


def driving(rows, total_steps, period):
    """(time to drive, steadiness) from evaluations.csv rows: the step of the first evaluation
    with DRIVES or more diverse episodes with a lap (total_steps + period if none), and the
    share of the later evaluations that reach DRIVES too (nan if none came later)."""
    laps = [(int(row["step"]), int(row["diverse_episodes_with_a_lap"])) for row in rows
            if row.get("diverse_episodes_with_a_lap", "") != ""]
    first = next((i for i, (_, n) in enumerate(laps) if n >= DRIVES), None)
    if first is None:
        return total_steps + period, math.nan
    later = [n >= DRIVES for _, n in laps[first + 1:]]
    return laps[first][0], (sum(later) / len(later) if later else math.nan)


def run_scores(folder, until=None, config=None):
    """The SCORES of one finished run folder at step `until` (default: its last step), as a dict
    (None where a checkpoint is missing): a longer run is scored as if it had stopped there.
    config: the run's settings (default: its config.json)."""
    if config is None:
        with open(os.path.join(folder, "config.json")) as f:
            config = json.load(f)
    try:  # a run continued past `until` by a longer study: last.pt is no longer its weights there
        with open(os.path.join(folder, "summary.json")) as f:
            final_step = json.load(f)["step"]
    except (OSError, ValueError, KeyError):
        final_step = config["total_steps"]
    until = until or final_step

    def laps(step):
        label = "last" if step == final_step else f"step_{step}"
        return heldout_score(folder, label, os.path.join(folder, f"{label}.pt"), step)

    scores = {f"laps_{step // 1000}k": laps(step) for step in SCORED_STEPS if step <= until}
    scores["laps_last"] = laps(until)
    rows = [row for row in read_evaluations(folder) if int(row["step"]) <= until]
    scores["time_to_drive"], scores["steady"] = driving(rows, until,
                                                        config.get("eval_every", 10_000))
    return scores


def read_heldout(path, variants, seeds):
    """{variant: runs} of `variants` from an earlier report's <study>_heldout.csv, only the runs
    of `seeds` (named <variant>_s<seed>), scored as they were there; ValueError naming what is
    missing (the file, a column, a variant or all of its seeds)."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as error:
        raise ValueError(f"{path}: {error.strerror}") from None
    missing = {"variant", "run", *SCORES} - set(rows[0] if rows else ())
    if missing:
        raise ValueError(f"{path}: not a held-out table (no column {', '.join(sorted(missing))})")
    present = sorted({row["variant"] for row in rows})
    by_run = {row["run"]: row for row in rows}
    groups = {}
    for variant in variants:
        if variant not in present:
            raise ValueError(f"{path}: no variant {variant!r} (it holds {', '.join(present)})")
        names = [f"{variant}_s{seed}" for seed in sorted(seeds)]  # the sweep's run names
        runs = [{"run": name, **{score: number(by_run[name][score]) for score in SCORES}}
                for name in names if name in by_run]
        if not runs:
            raise ValueError(f"{path}: variant {variant!r} has no run of seeds {seeds}")
        groups[variant] = runs
    return groups


def number(text):
    """A score as write_outputs wrote it: '' is a missing checkpoint (None), 'nan' undefined."""
    return None if text == "" else float(text)


def score_table(groups, score):
    """{variant: (runs, 1) array} of one score, runs without it left out (rliable's layout)."""
    return {name: np.array([[run[score]] for run in runs if run.get(score) is not None
                            and not math.isnan(run[score])]) for name, runs in groups.items()}


def bootstrap(table, statistic, seed):
    """{key: (point, low, high)}: rliable's estimate of statistic(*table[key]) with a stratified
    bootstrap 95% interval (one task, so the strata are the runs themselves)."""
    from rliable import library

    with warnings.catch_warnings():  # arch's notice that RandomState will be replaced
        warnings.simplefilter("ignore", FutureWarning)
        points, intervals = library.get_interval_estimates(
            table, statistic, reps=BOOTSTRAP_REPS, random_state=np.random.RandomState(seed))
    return {key: (float(points[key][0]), float(intervals[key][0, 0]),
                  float(intervals[key][1, 0])) for key in table}


def interval_estimates(groups, score, seed=0):
    """{variant: (IQM, low, high)} of one score over each variant's runs."""
    from rliable import metrics

    table = {name: values for name, values in score_table(groups, score).items() if len(values)}
    if not table:
        return {}
    return bootstrap(table, lambda x: np.array([metrics.aggregate_iqm(x)]), seed)


def improvement_estimates(groups, against, score="laps_last", seed=0):
    """{(x, y): (P(X > Y), low, high)} for each variant x not in `against` and each y in it:
    rliable's probability of improvement, the chance that a run of x scores higher than one of y
    (a tie counts half), with a stratified bootstrap 95% interval. A lower bound above 0.5 says
    x beats y; the IQM intervals of x and y may still touch (they are not paired)."""
    from rliable import metrics

    table = score_table(groups, score)
    pairs = {(x, y): (table[x], table[y]) for x in table for y in against
             if x not in against and y in table and len(table[x]) and len(table[y])}
    if not pairs:
        return {}
    return bootstrap(pairs, lambda x, y: np.array([metrics.probability_of_improvement(x, y)]),
                     seed)


def report_lines(groups, against=None):
    """Text table: per variant and score, the IQM [95% interval] and the runs' values; then the
    probability of improvement of the final weights' laps and of steadiness over each of
    `against` (default: the first variant, today's default)."""
    estimates = {score: interval_estimates(groups, score) for score in SCORES}
    lines = ["IQM over runs [stratified bootstrap 95% interval]; laps: share of 40 held-out "
             "diverse episodes with a full lap (seeds 200-239); time to drive: first evaluation "
             "with 8/10 diverse laps (never: total steps + 10,000); steady: share of the later "
             "evaluations at 8/10"]
    for name, runs in groups.items():
        lines.append(f"{name} ({len(runs)} runs)")
        for score in SCORES:
            values = [run.get(score) for run in runs]
            shown = ", ".join("-" if v is None or (isinstance(v, float) and math.isnan(v))
                              else f"{v:,.0f}" if score == "time_to_drive" else f"{v:.3f}"
                              for v in values)
            estimate = estimates[score].get(name)
            text = "-" if estimate is None else (
                "{:,.0f} [{:,.0f}, {:,.0f}]" if score == "time_to_drive"
                else "{:.3f} [{:.3f}, {:.3f}]").format(*estimate)
            lines.append(f"  {score:14s} {text:28s} runs: {shown}")
    for score, meaning in IMPROVED.items():
        improvements = improvement_estimates(groups, against or list(groups)[:1], score)
        if improvements:
            lines.append(f"probability of improvement, {score}: P(a run of X {meaning} than one "
                         f"of Y) [95% interval]")
        lines += [f"  P({x} > {y}) = {p:.2f} [{low:.2f}, {high:.2f}]"
                  for (x, y), (p, low, high) in improvements.items()]
    return lines, estimates


def write_outputs(groups, out_prefix, against=None):
    """<out>_heldout.csv (one row per run), <out>_rliable.png (IQM with intervals per score and
    the performance profile of the final weights); returns the text table (report_lines)."""
    lines, estimates = report_lines(groups, against)
    os.makedirs(os.path.dirname(os.path.abspath(out_prefix)), exist_ok=True)
    with open(f"{out_prefix}_heldout.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["variant", "run", *SCORES])
        for name, runs in groups.items():
            for run in runs:
                writer.writerow([name, run["run"], *("" if run.get(s) is None else run[s]
                                                     for s in SCORES)])
    draw(groups, estimates, f"{out_prefix}_rliable.png")
    return lines


def draw(groups, estimates, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library

    names = list(groups)
    shown = [s for s in SCORES if estimates[s]]
    fig, axes = plt.subplots(1, len(shown) + 1, figsize=(3.2 * (len(shown) + 1), 0.5 * len(names)
                                                         + 1.6))
    for ax, score in zip(axes, shown):
        for row, name in enumerate(names):
            if name in estimates[score]:
                point, low, high = estimates[score][name]
                ax.barh(row, high - low, left=low, height=0.6, color=f"C{row}", alpha=0.6)
                ax.plot([point, point], [row - 0.3, row + 0.3], color="k")
        ax.set_yticks(range(len(names)), names if ax is axes[0] else [""] * len(names))
        ax.set_title(f"{score} (IQM, 95% CI)", fontsize=9)
    taus = np.linspace(0, 1, 41)
    final = {name: np.array([[run["laps_last"]] for run in runs if run.get("laps_last")
                             is not None]) for name, runs in groups.items()}
    final = {name: values for name, values in final.items() if len(values)}
    profiles, _ = library.create_performance_profile(final, taus, reps=200)
    for row, name in enumerate(names):
        if name in profiles:
            axes[-1].plot(taus, profiles[name], color=f"C{row}", label=name)
    axes[-1].set_xlabel("held-out laps of the final weights (tau)")
    axes[-1].set_ylabel("share of runs above tau")
    if profiles:
        axes[-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="run folders; a variant is the name before _s<N>")
    parser.add_argument("--out", required=True, help="prefix of the CSV and the figure")
    parser.add_argument("--until", type=int, default=None,
                        help="score every run as if it had stopped at this step")
    args = parser.parse_args(argv)
    groups = {}
    for folder in args.runs:
        run = os.path.basename(os.path.normpath(folder))  # as the sweep's report names it
        groups.setdefault(run.rsplit("_s", 1)[0], []).append({"run": run,
                                                             **run_scores(folder, args.until)})
    print("\n".join(write_outputs(groups, args.out)))


if __name__ == "__main__":
    main()
