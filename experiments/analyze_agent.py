"""The paper's analysis figures for one checkpoint: action shares, t-SNE and saliency maps.

    python experiments/analyze_agent.py runs/NAME/best.pt --out results/NAME --episodes 3 --seed 3
    python experiments/analyze_agent.py runs/NAME/best.pt --out results/NAME --episodes 10 \
        --seed 3 --max-points 10000 --saliency-frames 6

The agent drives greedily from random starts through the trainer's own evaluation
(dqn_racer.drive_episodes, so it drives exactly as `dqn_racer.py --eval` does) with a policy
that records, every step, the state, the chosen action, the Q-values and the 512 activations of
the last hidden layer. Every other option is a dqn_racer.py flag (--episodes,
--seed, --track, --traffic, --random-start-steps, --eval-laps, ...); the network settings come
from the checkpoint. It writes

    <out>_actions.png    share of each action chosen (Figure 9)
    <out>_tsne.png       t-SNE of the hidden layer coloured by action and by max Q (Figure 10),
                         with the frames of the states at the embedding's extremes
    <out>_saliency.png   frames along the first episode and |dQ(s, chosen a) / d pixel|
    <out>_analysis.json  action shares, mean max Q, number of states, the evaluation summary

Needs the `plots` extra (matplotlib and scikit-learn).
"""
import argparse
import dataclasses
import json
import os
import pathlib
import sys

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import dqn_racer  # noqa: E402
import trainer_plumbing as plumbing  # noqa: E402

MIN_TSNE_STATES = 5  # t-SNE needs a perplexity below the number of points


def action_shares(actions, n_actions):
    """The fraction of steps on which each action 0..n_actions-1 was chosen."""
    actions = np.asarray(actions)
    if actions.size == 0:
        raise ValueError("action_shares: no actions given")
    if actions.min() < 0 or actions.max() >= n_actions:
        raise ValueError(f"action_shares: actions must be in [0, {n_actions}), got "
                         f"{actions.min()}..{actions.max()}")
    return np.bincount(actions, minlength=n_actions) / actions.size


def saliency_map(q_net, state):
    """|dQ(s, a) / ds| for the greedy action a, the max over channels per pixel, divided by its
    maximum: an (H, W) float array in [0, 1] (all zeros if Q does not depend on s at all).

    state: one (H, W, channels) uint8 state as the agent sees it."""
    device = next(q_net.parameters()).device
    pixels = torch.tensor(state, dtype=torch.float32, device=device, requires_grad=True)
    q = q_net(pixels.unsqueeze(0))[0]  # the network scales by 1/255 itself
    q[q.argmax()].backward()
    saliency = pixels.grad.abs().amax(dim=-1).cpu().numpy()
    peak = saliency.max()
    return saliency / peak if peak > 0 else saliency


def pick_thumbnail_indices(points, k):
    """Indices of k distinct points at the extremes of a 2-D point cloud: for k directions evenly
    spaced around the circle (the first along +x), the point furthest along that direction not
    already picked. At most len(points) indices."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"pick_thumbnail_indices: points must be (n, 2), got {points.shape}")
    if k < 0:
        raise ValueError(f"pick_thumbnail_indices: k must be >= 0, got {k}")
    picked = []
    for angle in 2 * np.pi * np.arange(min(k, len(points))) / k:
        scores = points @ np.array([np.cos(angle), np.sin(angle)])
        scores[picked] = -np.inf
        picked.append(int(scores.argmax()))
    return picked


def subsample(n, max_points, seed):
    """Sorted indices of at most max_points of range(n), drawn without replacement."""
    if max_points <= 0:
        raise ValueError(f"--max-points must be > 0, got {max_points}")
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))


def evenly_spaced(n, k):
    """k distinct indices spread evenly over range(n), first and last included."""
    return np.unique(np.linspace(0, n - 1, min(k, n)).round().astype(int))


@dataclasses.dataclass
class Recording:
    """What the agent saw and did at every step, in driving order."""
    states: list = dataclasses.field(default_factory=list)
    actions: list = dataclasses.field(default_factory=list)
    q_values: list = dataclasses.field(default_factory=list)
    hidden: list = dataclasses.field(default_factory=list)


def recording_policy(q_net, device, recording):
    """The greedy policy of dqn_racer's evaluation, also recording into `recording`. A forward
    hook on the ReLU after the 512-unit layer keeps that layer's latest activations."""
    latest = {}
    q_net.head[1].register_forward_hook(
        lambda module, inputs, output: latest.update(hidden=output[0]))

    def policy(state, env):
        qs = dqn_racer.q_values(q_net, state, device)
        action = int(qs.argmax())
        recording.states.append(state)
        recording.actions.append(action)
        recording.q_values.append(qs)
        recording.hidden.append(latest["hidden"].cpu().numpy())
        return action, qs

    return policy


def last_frame(state, obs_mode):
    """The newest frame of a stacked state, as an image for matplotlib."""
    channels = 3 if obs_mode == "rgb" else 1
    frame = state[..., -channels:]
    return frame if channels == 3 else frame[..., 0]


def plot_actions(plt, shares, names, title, path):
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(names)), 4))
    bars = ax.bar(range(len(names)), 100 * shares, color="tab:blue")
    ax.bar_label(bars, labels=[f"{100 * s:.1f}%" for s in shares])
    ax.set_xticks(range(len(names)), names)
    if len(names) > 3:  # the nine names of the full action set overlap when level
        ax.tick_params(axis="x", labelrotation=30)
    ax.set_ylabel("% of steps")
    ax.set_ylim(0, 110)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tsne(plt, points, actions, max_q, frames, thumbnails, names, title, path):
    from matplotlib.offsetbox import AnnotationBbox, OffsetImage

    fig, (by_action, by_q) = plt.subplots(1, 2, figsize=(13, 6))
    colours = plt.get_cmap("tab10")
    for a, name in enumerate(names):
        chosen = actions == a
        if chosen.any():
            by_action.scatter(*points[chosen].T, s=8, color=colours(a), label=name)
    by_action.legend(markerscale=2, fontsize=8)
    by_action.set_title("(a) coloured by the action chosen")
    scatter = by_q.scatter(*points.T, s=8, c=max_q, cmap="plasma")
    fig.colorbar(scatter, ax=by_q, label="max Q")
    by_q.set_title("(b) coloured by max Q")
    centre = points.mean(axis=0)
    for ax in (by_action, by_q):
        ax.set_xticks([])
        ax.set_yticks([])
        ax.margins(0.45)  # room for the thumbnails inside the axes
        for i in thumbnails:
            outward = points[i] - centre
            outward = 45 * outward / (np.linalg.norm(outward) or 1.0)
            box = AnnotationBbox(OffsetImage(frames[i], zoom=56 / frames[i].shape[1],
                                             cmap="gray"),
                                 points[i], xybox=tuple(outward), boxcoords="offset points",
                                 pad=0.2, arrowprops={"arrowstyle": "->", "color": "black"})
            ax.add_artist(box)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_saliency(plt, frames, maps, captions, title, path):
    fig, axes = plt.subplots(2, len(frames), figsize=(max(8, 3 * len(frames)), 6.6),
                             squeeze=False)
    for column, (frame, saliency, caption) in enumerate(zip(frames, maps, captions)):
        axes[0, column].imshow(frame, cmap="gray", vmin=0, vmax=255)
        axes[0, column].set_title(caption, fontsize=9)
        axes[1, column].imshow(saliency, cmap="inferno", vmin=0, vmax=1)
        for ax in axes[:, column]:
            ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    # One parser for the analysis' options and dqn_racer's flags, so they mix in any order.
    parser = plumbing.build_parser(dqn_racer.Args)
    parser.description = __doc__.splitlines()[0]
    own = parser.add_argument_group("analysis (every other option is a dqn_racer.py flag)")
    own.add_argument("checkpoint", help="a .pt file written by dqn_racer.py")
    own.add_argument("--out", required=True,
                     help="prefix of the files to write: <out>_actions.png, ...")
    own.add_argument("--max-points", type=int, default=2000,
                     help="t-SNE of at most this many states, a seeded random subsample "
                          "(default: %(default)s)")
    own.add_argument("--thumbnails", type=int, default=4,
                     help="frames attached to the t-SNE points at the embedding's extremes "
                          "(default: %(default)s)")
    own.add_argument("--saliency-frames", type=int, default=4,
                     help="saliency maps of this many states spread over the first episode "
                          "(default: %(default)s)")
    given = vars(parser.parse_args(argv))
    known = argparse.Namespace(**{name: given.pop(name) for name in
                                  ("checkpoint", "out", "max_points", "thumbnails",
                                   "saliency_frames")})
    args = dqn_racer.Args(**given)
    try:
        plumbing.validate(args)
        if known.max_points < MIN_TSNE_STATES:
            raise ValueError(f"--max-points must be >= {MIN_TSNE_STATES}, got {known.max_points}")
        if known.saliency_frames <= 0:
            raise ValueError(f"--saliency-frames must be > 0, got {known.saliency_frames}")
        if known.thumbnails < 0:
            raise ValueError(f"--thumbnails must be >= 0, got {known.thumbnails}")
        weights, saved = plumbing.load_weights(known.checkpoint)
        plumbing.check_compatible(saved, given, f"checkpoint {known.checkpoint!r}")
    except ValueError as error:
        parser.error(str(error))
    args = dataclasses.replace(args, **{key: saved[key] for key in plumbing.NETWORK_KEYS})

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    device = plumbing.select_device(args.device)
    plumbing.seed_everything(args.seed, device, args.threads)
    q_net = dqn_racer.make_network(plumbing.network_config(args), device)
    q_net.load_state_dict(weights)
    q_net.eval()
    recording = Recording()
    summary = dqn_racer.drive_episodes(args, recording_policy(q_net, device, recording),
                                       known.checkpoint)
    n_states = len(recording.actions)
    if n_states < MIN_TSNE_STATES:
        parser.error(f"the agent drove only {n_states} steps in all: t-SNE needs at least "
                     f"{MIN_TSNE_STATES}; drive more --episodes")
    env = dqn_racer.make_env(args)
    names = env.unwrapped.action_names
    env.close()
    actions = np.array(recording.actions)
    max_q = np.array(recording.q_values).max(axis=1)
    shares = action_shares(actions, len(names))
    label = (f"{known.checkpoint}: {n_states} states from {args.episodes} episode(s), "
             f"seed {args.seed}")
    os.makedirs(os.path.dirname(os.path.abspath(known.out)), exist_ok=True)
    paths = {kind: f"{known.out}_{kind}.png" for kind in ("actions", "tsne", "saliency")}

    plot_actions(plt, shares, names, f"actions chosen\n{label}", paths["actions"])

    sample = subsample(n_states, known.max_points, args.seed)
    hidden = np.array(recording.hidden)[sample]
    perplexity = min(30.0, (len(sample) - 1) / 3)
    points = TSNE(n_components=2, perplexity=perplexity, init="pca",
                  random_state=args.seed).fit_transform(hidden)
    frames = [last_frame(recording.states[i], args.obs_mode) for i in sample]
    plot_tsne(plt, points, actions[sample], max_q[sample], frames,
              pick_thumbnail_indices(points, known.thumbnails), names,
              f"t-SNE of the 512 activations of the last hidden layer ({len(sample)} of "
              f"{n_states} states)\n{label}", paths["tsne"])

    saliency_steps = evenly_spaced(summary["episodes"][0]["steps"], known.saliency_frames)
    plot_saliency(plt, [last_frame(recording.states[i], args.obs_mode) for i in saliency_steps],
                  [saliency_map(q_net, recording.states[i]) for i in saliency_steps],
                  [f"step {i}: {names[actions[i]]}" for i in saliency_steps],
                  f"top: the newest frame of states along episode 0, the greedy action a\n"
                  f"bottom: saliency |dQ(s, a) / d pixel|, max over channels\n{label}",
                  paths["saliency"])

    analysis = {"checkpoint": known.checkpoint, "config": plumbing.network_config(args),
                "seed": args.seed, "states": n_states, "action_names": list(names),
                "action_shares": dict(zip(names, shares.tolist())),
                "mean_max_q": float(max_q.mean()), "tsne_states": len(sample),
                "saliency_steps": saliency_steps.tolist(), "figures": paths,
                "evaluation": summary}
    with open(f"{known.out}_analysis.json", "w") as f:
        json.dump(analysis, f, indent=2)
    print(f"wrote {', '.join(paths.values())}, {known.out}_analysis.json")
    return analysis


if __name__ == "__main__":
    main()
