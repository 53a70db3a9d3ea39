"""Draw the tutorial's explanatory figures into docs/ (needs the `plots` extra: matplotlib).

    python tools/make_figures.py            # docs/nature_cnn.png, docs/heap_segments.png,
                                            # docs/projection.png

The numbers in the figures come from the project's own code (replay_ext's segment boundaries,
sim.track's camera constants), so the pictures cannot drift from what the code does.
"""
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import FancyBboxPatch, Rectangle  # noqa: E402

from replay_ext import RankBasedHeap  # noqa: E402
from sim.track import CAMERA_DEPTH, CAMERA_HEIGHT, PLAYER_Z, ROAD_WIDTH, SEGMENT_LENGTH  # noqa: E402

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs"


def nature_cnn(path):
    """Figure 1 of the paper: the layers of the Nature CNN with their output shapes."""
    layers = [("input\n84×84×3", 84, 3, "#cfe8ff"),
              ("conv 8×8 /4\n20×20×32", 20, 32, "#ffd9a8"),
              ("conv 4×4 /2\n9×9×64", 9, 64, "#ffd9a8"),
              ("conv 3×3 /1\n7×7×64", 7, 64, "#ffd9a8"),
              ("fc 512\n(ReLU)", 512, 1, "#d4f4c4"),
              ("Q(s, a)\n3 actions", 3, 1, "#f7c6d9")]
    fig, ax = plt.subplots(figsize=(10, 2.8))
    x = 0.0
    for label, size, depth, colour in layers:
        height = 0.6 + 1.4 * np.sqrt(size / 512) if depth == 1 else 0.5 + 1.6 * size / 84
        width = 0.25 + 0.9 * np.log2(depth + 1) / 6
        ax.add_patch(FancyBboxPatch((x, -height / 2), width, height, boxstyle="round,pad=0.02",
                                    facecolor=colour, edgecolor="black"))
        ax.text(x + width / 2, -1.35, label, ha="center", va="top", fontsize=9)
        x += width + 0.9
        if label.startswith("Q"):
            break
        ax.annotate("", xy=(x - 0.05, 0), xytext=(x - 0.85, 0),
                    arrowprops=dict(arrowstyle="->", color="gray"))
    ax.set_xlim(-0.3, x + 0.2)
    ax.set_ylim(-2.1, 1.3)
    ax.axis("off")
    ax.set_title("The Nature CNN (paper, Figure 1): every layer but the last is followed by a ReLU")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def heap_segments(path, n=64, k=8, alpha=0.7):
    """Rank probabilities P(rank) and the k equal-mass segments; a small heap above them."""
    heap = RankBasedHeap(n, alpha=alpha, batch_size=k, seed=0)
    rng = np.random.default_rng(0)
    for i in range(n):
        heap.add(i)
    heap.update_priorities(np.arange(n), rng.exponential(1.0, n))
    boundaries = heap.segment_boundaries()
    ranks = np.arange(1, n + 1)
    probability = ranks ** -alpha / np.sum(ranks ** -alpha)

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 6.5), height_ratios=[1, 1.2])
    priorities = heap.heap_priorities()[:15]
    for slot, priority in enumerate(priorities):
        level = int(np.log2(slot + 1))
        index_in_level = slot + 1 - 2 ** level
        x = (index_in_level + 0.5) / 2 ** level
        y = -level
        if slot:
            parent = (slot - 1) // 2
            parent_level = int(np.log2(parent + 1))
            px = (parent + 1 - 2 ** parent_level + 0.5) / 2 ** parent_level
            top.plot([x, px], [y, y + 1], color="gray", lw=0.8, zorder=1)
        top.scatter([x], [y], s=650, color="#ffd9a8", edgecolor="black", zorder=2)
        top.text(x, y, f"{priority:.2f}", ha="center", va="center", fontsize=7, zorder=3)
        top.text(x, y - 0.42, f"slot {slot}", ha="center", va="center", fontsize=6, color="gray")
    top.set_title("A binary max-heap of |TD error| (first 4 levels): every parent ≥ its children;"
                  " array slot s stands in for rank s + 1")
    top.set_xlim(0, 1)
    top.set_ylim(-3.7, 0.6)
    top.axis("off")

    colours = plt.cm.tab10(np.arange(k) % 10)
    for j in range(k):
        lo, hi = boundaries[j], boundaries[j + 1]
        bottom.add_patch(Rectangle((lo - 0.5, 0), hi - lo + 1, probability.max() * 1.08,
                                   color=colours[j], alpha=0.18, lw=0))
        bottom.text((lo + hi) / 2, probability.max() * 1.1, f"{j}", ha="center", fontsize=8)
    bottom.bar(ranks, probability, color="#3a6ea5", width=0.8)
    bottom.set_xlabel("rank (1 = largest |TD error|)")
    bottom.set_ylabel("P(rank)")
    bottom.set_title(f"P(rank) = rank^-{alpha} / Σ, cut into k = {k} segments of equal mass "
                     f"(N = {n}), one draw per segment\nsegment_boundaries() = "
                     f"{[int(b) for b in boundaries]}", fontsize=9)
    bottom.set_xlim(0, n + 1)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def projection(path, width=480, height=360):
    """Side view of the camera above a flat road and the screen rows the segment edges land on."""
    distances = np.array([2000.0, 4000.0, 8000.0, 16000.0])
    scale = CAMERA_DEPTH / distances
    rows = np.floor(height / 2 + scale * CAMERA_HEIGHT * height / 2 + 0.5)
    half_widths = np.floor(scale * ROAD_WIDTH * width / 2 + 0.5)

    fig, (side, screen) = plt.subplots(1, 2, figsize=(11, 3.8), width_ratios=[1.6, 1])
    side.plot([0, 17000], [0, 0], color="black")
    for z in range(0, 17000, SEGMENT_LENGTH * 10):
        side.plot([z, z], [0, 60], color="gray", lw=0.5)
    side.scatter([0], [CAMERA_HEIGHT], color="red", zorder=3)
    side.text(150, CAMERA_HEIGHT + 60, "camera (height 1000)", color="red")
    for z, row in zip(distances, rows):
        side.plot([0, z], [CAMERA_HEIGHT, 0], color="#3a6ea5", lw=0.8)
        side.text(z, -140, f"z = {int(z)}\nrow {int(row)}", ha="center", va="top", fontsize=8)
    side.set_ylim(-600, 1400)
    side.set_xlabel("distance ahead of the camera (world units; a segment is 200)")
    side.set_title("scale = cameraDepth / z,  screen_y = H/2 + scale · 1000 · H/2")
    side.set_yticks([])

    screen.add_patch(Rectangle((0, 0), width, height / 2, color="#72D7EE"))
    screen.add_patch(Rectangle((0, height / 2), width, height / 2, color="#10AA10"))
    edges = np.concatenate([[height], rows])  # the player's z projects onto the bottom row
    halves = np.concatenate([[np.floor(CAMERA_DEPTH / PLAYER_Z * ROAD_WIDTH * width / 2 + 0.5)],
                             half_widths])
    for (y1, w1), (y2, w2) in zip(zip(edges[:-1], halves[:-1]), zip(edges[1:], halves[1:])):
        screen.fill([width / 2 - w1, width / 2 + w1, width / 2 + w2, width / 2 - w2],
                    [y1, y1, y2, y2], color="#6B6B6B", edgecolor="white", lw=0.5)
    for row, half in zip(rows, half_widths):
        screen.text(width / 2 + half + 6, row, f"row {int(row)}, half width {int(half)}",
                    fontsize=7, va="center")
    screen.set_xlim(0, width)
    screen.set_ylim(height, 0)
    screen.set_title(f"on a {width}×{height} screen (horizon at row {height // 2})")
    screen.set_xticks([])
    screen.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    DOCS.mkdir(exist_ok=True)
    nature_cnn(DOCS / "nature_cnn.png")
    heap_segments(DOCS / "heap_segments.png")
    projection(DOCS / "projection.png")
    print(f"wrote nature_cnn.png, heap_segments.png, projection.png to {DOCS}")


if __name__ == "__main__":
    main()
