"""Your lap times against the agent's: a sim.play recording beside a trainer evaluation.

    python -m sim.play --max-laps 2 --record me.npz
    python dqn_racer.py --eval checkpoints/racer.pt --json eval.json
    python experiments/compare_human.py me.npz --eval-json eval.json

The recording (an episodes file, sim.recording) holds every lap the person completed; the
evaluation JSON's episodes each carry a "lap_times" list (seconds of game time), so both count
0.2 s of game time per step. Drive the track the evaluation used (the same --track and traffic)
for a fair comparison.
"""
import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from sim.recording import load_episodes  # noqa: E402
from sim.render import format_lap_time  # noqa: E402


def agent_lap_times(evaluation):
    """Every lap of an evaluation JSON ({"episodes": [{"lap_times": [...]}, ...]}), in order."""
    episodes = evaluation.get("episodes")
    if not isinstance(episodes, list):
        raise ValueError('the evaluation JSON has no "episodes" list')
    laps = []
    for number, episode in enumerate(episodes):
        if "lap_times" not in episode:
            raise ValueError(f'episode {number} of the evaluation JSON has no "lap_times" '
                             f"(written by an older dqn_racer.py --eval --json)")
        laps += [float(seconds) for seconds in episode["lap_times"]]
    return laps


def describe(who, laps):
    if not laps:
        return f"{who}: no lap completed"
    plural = "s" if len(laps) > 1 else ""
    return (f"{who}: {len(laps)} lap{plural}, best {format_lap_time(min(laps))}, "
            f"mean {format_lap_time(sum(laps) / len(laps))}")


def recorded_laps(path):
    """Every lap of an episodes file (sim.play --record), in order."""
    episodes, _ = load_episodes(path)
    return [seconds for episode in episodes for seconds in episode.lap_times()]


def comparison(human_laps, agent_laps):
    """The lines to print: each side's laps, then the best laps' difference."""
    lines = [describe("you", human_laps), describe("the agent", agent_laps)]
    if human_laps and agent_laps:
        gap = min(human_laps) - min(agent_laps)
        lines.append(f"your best lap is {abs(gap):.1f} s {'slower' if gap > 0 else 'faster'} "
                     f"than the agent's" if gap else "your best lap is as fast as the agent's")
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", help="a `python -m sim.play --record FILE.npz` file (an "
                        "episodes file)")
    parser.add_argument("--eval-json", required=True,
                        help="a `python dqn_racer.py --eval CKPT --json FILE` file")
    args = parser.parse_args(argv)
    try:
        human_laps = recorded_laps(args.recording)
        agent_laps = agent_lap_times(json.loads(pathlib.Path(args.eval_json).read_text()))
    except (OSError, ValueError) as error:
        parser.error(str(error))
    lines = comparison(human_laps, agent_laps)
    print("\n".join(lines))
    return lines


if __name__ == "__main__":
    main()
