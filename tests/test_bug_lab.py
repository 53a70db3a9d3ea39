"""The silent-bug lab: `--bug NAME` and `--bug mystery` switch one of the original project's
bugs on for a run, the run's config records it without naming a mystery one, --resume keeps
it, and the trainer module is itself again afterwards; every eight mystery seeds hold each bug
twice in an order that cannot be read off; the lab's first-difference view of two runs."""
import csv
import json
import pathlib
import re
import sys

import pytest

import trainer_plumbing as plumbing

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHORT = ["--track", "easy", "--obs-size", "36", "--replay-size", "500", "--learning-starts",
         "100", "--eps-decay-steps", "100", "--target-period", "10", "--max-episode-steps", "60",
         "--eval-every", "1000", "--episodes", "1", "--eval-laps", "1", "--threads", "1"]


def epsilons(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return [float(row["epsilon"]) for row in csv.DictReader(f)]


def rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return [{k: v for k, v in row.items() if k != "steps_per_second"}
                for row in csv.DictReader(f)]


def test_the_answer_key_is_the_trainers_choice():
    key = (ROOT / "exercises" / "mystery_lab_answers.md").read_text()
    table = {int(seed): bug for seed, bug in re.findall(r"^\| (\d+) \| `([\w-]+)` \|", key,
                                                        re.M)}
    assert sorted(table) == list(range(24)), "the key lists seeds 0-23"
    assert all(plumbing.mystery_bug(seed) == bug for seed, bug in table.items())


def mystery_order(block):
    return [plumbing.mystery_bug(seed) for seed in range(8 * block, 8 * block + 8)]


def test_every_eight_mystery_seeds_hold_each_bug_twice():
    """A class handed seeds 0-7 (or 8-15, ...) in order meets each of the four bugs twice."""
    for block in range(125):
        order = mystery_order(block)
        assert sorted(order) == sorted(2 * list(plumbing.SILENT_BUGS)), (
            f"seeds {8 * block}-{8 * block + 7} give {order}")


def test_the_mystery_order_cannot_be_read_off():
    """Neither a repeating pattern inside a block of eight seeds nor the same order in the next
    block: knowing some seeds' bugs does not give away the others'."""
    orders = [mystery_order(block) for block in range(3)]
    assert all(order[:4] != order[4:] for order in orders), orders
    assert all(order[0::2] != order[1::2] for order in orders), orders
    assert orders[0] != orders[1] != orders[2] != orders[0], orders
    assert len({order[0] for order in orders}) > 1, "seeds 0, 8 and 16 differ"


def test_a_mystery_run_records_only_mystery_and_behaves_as_its_bug(dqn, tmp_path, capsys):
    seed = next(s for s in range(100) if plumbing.mystery_bug(s) == "unclamped-epsilon")
    dqn.main([*SHORT, "--total-steps", "300", "--bug", "mystery", "--mystery-seed", str(seed),
              "--runs-dir", str(tmp_path), "--run-name", "mystery"])
    out = capsys.readouterr().out
    assert "silent-bug lab" in out and "epsilon" not in out.split("silent-bug lab")[1][:200]
    config = json.loads((tmp_path / "mystery" / "config.json").read_text())
    assert config["bug"] == "mystery" and config["mystery_seed"] == seed
    assert "unclamped" not in (tmp_path / "mystery" / "config.json").read_text()
    assert min(epsilons(tmp_path / "mystery")) < 0, "this mystery is the unclamped epsilon"
    dqn.main([*SHORT, "--total-steps", "300", "--bug", "unclamped-epsilon",
              "--runs-dir", str(tmp_path), "--run-name", "named"])
    assert rows(tmp_path / "mystery") == rows(tmp_path / "named")
    assert dqn.linear_epsilon(10**6, 1.0, 0.1, 100) == pytest.approx(0.1), (
        "after the run the trainer's own functions are back")


def test_resume_keeps_the_mystery_bug(dqn, tmp_path):
    seed = next(s for s in range(100) if plumbing.mystery_bug(s) == "unclamped-epsilon")
    flags = [*SHORT, "--bug", "mystery", "--mystery-seed", str(seed), "--runs-dir", str(tmp_path)]
    dqn.main([*flags, "--total-steps", "300", "--run-name", "whole"])
    dqn.main([*flags, "--total-steps", "150", "--checkpoint-every", "150", "--run-name", "split"])
    dqn.main(["--resume", str(tmp_path / "split"), "--total-steps", "300"])
    assert rows(tmp_path / "split") == rows(tmp_path / "whole")
    assert min(epsilons(tmp_path / "split")) < 0


@pytest.mark.parametrize("bug", sorted(plumbing.SILENT_BUGS))
def test_each_named_bug_patches_and_restores_the_trainer(dqn, bug):
    import argparse

    originals = {name: getattr(dqn, name) for name in ("learn", "huber_loss", "linear_epsilon")}
    forward = dqn.QNetwork.forward
    with plumbing.silent_bug(dqn, argparse.Namespace(bug=bug, mystery_seed=0, eval="")):
        changed = [name for name, f in originals.items() if getattr(dqn, name) is not f]
        changed += ["forward"] if dqn.QNetwork.forward is not forward else []
        assert len(changed) == 1, f"--bug {bug} must patch exactly one thing, patched {changed}"
    assert all(getattr(dqn, name) is f for name, f in originals.items())
    assert dqn.QNetwork.forward is forward


def write_metrics(folder, rows):
    """A run folder whose metrics.csv holds rows of (step, mean_q, loss, steps_per_second)."""
    folder.mkdir()
    lines = [",".join(plumbing.METRICS)] + [
        f"{step},{i},0,0,{q},{loss},1,0,0,{speed}" for i, (step, q, loss, speed) in
        enumerate(rows)]
    (folder / "metrics.csv").write_text("\n".join(lines) + "\n")
    return str(folder)


def test_the_labs_first_difference_names_the_episode_and_its_columns(tmp_path):
    """plot_runs --first-difference: runs of one seed agree up to the first change a bug makes;
    the wall-clock column never counts."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import plot_runs

    correct = write_metrics(tmp_path / "correct", [(90, "", "", 50), (100, 0.1, 0.2, 9),
                                                   (130, 0.3, 0.1, 9)])
    paper = write_metrics(tmp_path / "paper", [(90, "", "", 70), (100, 0.1, 0.4, 8),
                                               (125, 0.2, 0.3, 9)])
    shared, (a, b), columns = plot_runs.first_difference(plot_runs.metrics_rows(correct),
                                                         plot_runs.metrics_rows(paper))
    assert shared == 1 and columns == ["loss"] and (a["loss"], b["loss"]) == ("0.2", "0.4")
    assert plot_runs.describe_first_difference(correct, paper) == (
        f"{correct} and {paper} agree on their first 1 episodes (to step 90); the next differs "
        f"in loss 0.2 / 0.4")
    shorter = write_metrics(tmp_path / "shorter", [(90, "", "", 1), (100, 0.1, 0.2, 2)])
    assert plot_runs.describe_first_difference(correct, shorter) == (
        f"{correct} and {shorter} agree on all of their 2 common episodes (to step 100)")
