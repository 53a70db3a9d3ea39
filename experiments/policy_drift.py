"""How far apart are a run's checkpoints? Their greedy actions and action gaps on the same states.

    python experiments/policy_drift.py runs/NAME/best.pt runs/NAME/step_*.pt \
        --eval-starts diverse --episodes 10 --seed 300 --json results/NAME_policy_drift.json

The first checkpoint (the reference) drives greedily through the trainer's own evaluation
(dqn_racer.drive_episodes, as `dqn_racer.py --eval` drives), and the states it meets are kept.
Every checkpoint then computes its Q-values on those states. Printed per checkpoint, in the
order given: the share of states on which its greedy action is the reference's and the previous
checkpoint's, the median of its max Q, and its action gap (best Q minus second best) as the
median and as the share of states where the gap is below 1% of max Q. Every other option is a
dqn_racer.py flag (--episodes, --seed, --eval-starts, --track, ...); the network settings come
from the checkpoints, which must all share them.
"""
import dataclasses
import json
import pathlib
import sys

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import dqn_racer  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402
from analyze_agent import Recording, recording_policy  # noqa: E402

SMALL_GAP = 0.01  # of max Q: a gap this small flips with a 1% change of the values


def action_gaps(q_values):
    """(N, A) Q-values -> (N,) the best value minus the second best (0 on a tie)."""
    q_values = np.asarray(q_values, dtype=np.float64)
    if q_values.ndim != 2 or q_values.shape[1] < 2:
        raise ValueError(f"action gaps need (states, actions >= 2) Q-values, got {q_values.shape}")
    top_two = np.sort(q_values, axis=1)[:, -2:]
    return top_two[:, 1] - top_two[:, 0]


def agreement(q_a, q_b):
    """The share of states on which the greedy actions of two (N, A) Q-value arrays agree."""
    q_a, q_b = np.asarray(q_a), np.asarray(q_b)
    if q_a.shape != q_b.shape or q_a.size == 0:
        raise ValueError(f"agreement needs two non-empty arrays of one shape, got {q_a.shape} "
                         f"and {q_b.shape}")
    return float(np.mean(q_a.argmax(axis=1) == q_b.argmax(axis=1)))


@torch.no_grad()
def q_values_of(q_net, states, device, batch=256):
    """(N, A) Q-values of a list of uint8 states, computed in batches."""
    return np.concatenate([
        q_net(torch.from_numpy(np.stack(states[i:i + batch])).to(device)).cpu().numpy()
        for i in range(0, len(states), batch)])


def drift_rows(names, q_values):
    """Per checkpoint: agreement with the first and the previous, max Q and its action gaps."""
    rows = []
    for i, (name, q) in enumerate(zip(names, q_values)):
        gaps, max_q = action_gaps(q), q.max(axis=1)
        rows.append({"checkpoint": name,
                     "agrees_with_reference": agreement(q, q_values[0]),
                     "agrees_with_previous": agreement(q, q_values[i - 1]) if i else None,
                     "median_max_q": float(np.median(max_q)),
                     "median_action_gap": float(np.median(gaps)),
                     "small_gap_share": float(np.mean(gaps < SMALL_GAP * np.abs(max_q)))})
    return rows


def main(argv=None):
    # One parser for this script's options and dqn_racer's flags, so they mix in any order.
    parser = plumbing.build_parser(dqn_racer.Args)
    parser.description = __doc__.splitlines()[0]
    parser.add_argument("checkpoints", nargs="+", help="the reference .pt file, then the others")
    given = vars(parser.parse_args(argv))
    paths, out = given.pop("checkpoints"), given.pop("json", "")  # --json: the drift's file
    args = dqn_racer.Args(**given)
    try:
        plumbing.validate(args)
        if len(paths) < 2:
            raise ValueError("give at least two checkpoints: the reference and one to compare")
        plumbing.check_outputs(dataclasses.replace(args, json=out, eval=paths[0]))
        loaded = [plumbing.load_weights(path) for path in paths]
        network = {key: loaded[0][1][key] for key in plumbing.NETWORK_KEYS}
        for path, (_, saved) in zip(paths, loaded):
            plumbing.check_compatible(saved, given, f"checkpoint {path!r}")
            if {key: saved[key] for key in plumbing.NETWORK_KEYS} != network:
                raise ValueError(f"checkpoint {path!r} has another network than {paths[0]!r} "
                                 f"({network})")
    except ValueError as error:
        parser.error(str(error))
    args = dataclasses.replace(args, **network)

    device = plumbing.select_device(args.device)
    plumbing.seed_everything(args.seed, device, args.threads)
    nets = []
    for weights, _ in loaded:
        q_net = dqn_racer.make_network(network, device)
        q_net.load_state_dict(weights)
        nets.append(q_net.eval())
    recording = Recording()
    summary = dqn_racer.drive_episodes(args, recording_policy(nets[0], device, recording),
                                       paths[0], quiet=True)
    q_values = [q_values_of(q_net, recording.states, device) for q_net in nets]
    rows = drift_rows(paths, q_values)
    print(f"{len(recording.states)} states driven by {paths[0]} "
          f"({args.episodes} episodes, {args.eval_starts} starts, seed {args.seed})")
    print("checkpoint | same action as the reference | as the previous | median max Q | "
          "median action gap | gap < 1% of max Q")
    for row in rows:
        previous = "-" if row["agrees_with_previous"] is None else \
            f"{row['agrees_with_previous']:.1%}"
        print(f"{row['checkpoint']} | {row['agrees_with_reference']:.1%} | {previous} | "
              f"{row['median_max_q']:.2f} | {row['median_action_gap']:.4f} | "
              f"{row['small_gap_share']:.1%}")
    result = {"states": len(recording.states), "seed": args.seed,
              "eval_starts": args.eval_starts, "episodes": args.episodes, "rows": rows,
              "reference_drive": summary["total"],
              "reference_episode_steps": [episode["steps"] for episode in summary["episodes"]]}
    if out:
        plumbing.atomic_write(out, lambda f: f.write(json.dumps(result, indent=2).encode()))
    return result


if __name__ == "__main__":
    main()
