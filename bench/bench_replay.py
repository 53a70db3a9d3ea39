"""Benchmark of the prioritized-replay structure alone (no frames): iterations per second.

One iteration is what the trainer does per learning step: add 1 transition (overwriting the
oldest ring-buffer slot), sample a batch of 32 with importance weights, update the 32
priorities. The buffer is full (N transitions with random priorities) before timing starts.

Peers, in the same run: replay_ext.RankBasedHeap (rank-based, C++ binary heap), cpprb's
PrioritizedReplayBuffer (proportional, C++ segment tree) and PyRankHeap (the same rank-based
binary heap in pure Python, tests/reference_rank_heap.py). Also times a full sort() of a 10^6
heap. Numbers are the best of a few repeats: the machine is shared, so compare ratios.

    python bench/bench_replay.py            # N = 1e5 and 1e6
    python bench/bench_replay.py --quick    # a short run
"""
import argparse
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from reference_rank_heap import PyRankHeap  # noqa: E402
from replay_ext import RankBasedHeap  # noqa: E402

BATCH, ALPHA, BETA = 32, 0.7, 0.4


class ReplayExtPeer:
    name = "replay_ext RankBasedHeap (rank, C++ heap)"

    def __init__(self, n, priorities):
        self.heap = RankBasedHeap(n, alpha=ALPHA, batch_size=BATCH, seed=0)
        for transition_id in range(n):
            self.heap.add(transition_id)
        self.heap.update_priorities(np.arange(n), priorities)
        self.heap.sort()

    def add(self, transition_id):
        self.heap.add(transition_id)

    def sample(self):
        batch = self.heap.sample(BETA)
        return batch.ids, batch.weights

    def update_priorities(self, ids, priorities):
        self.heap.update_priorities(ids, priorities)


class CpprbPeer:
    name = "cpprb PrioritizedReplayBuffer (proportional)"

    def __init__(self, n, priorities):
        from cpprb import PrioritizedReplayBuffer

        self.buffer = PrioritizedReplayBuffer(n, {"obs": {"shape": 1}}, alpha=ALPHA)
        self.buffer.add(obs=np.zeros((n, 1)))
        self.buffer.update_priorities(np.arange(n), priorities)

    def add(self, transition_id):
        self.buffer.add(obs=0.0)  # cpprb picks the ring slot itself

    def sample(self):
        batch = self.buffer.sample(BATCH, beta=BETA)
        return batch["indexes"], batch["weights"]

    def update_priorities(self, ids, priorities):
        self.buffer.update_priorities(ids, priorities)


class PythonPeer(ReplayExtPeer):
    """The same calls on PyRankHeap, which has RankBasedHeap's API."""

    name = "PyRankHeap (rank, pure-Python heap)"

    def __init__(self, n, priorities):
        self.heap = PyRankHeap(n, alpha=ALPHA, batch_size=BATCH, seed=0)
        self.heap.heap = [[float(p), i] for i, p in enumerate(priorities)]
        self.heap.sort()  # a sorted array is a valid heap, and builds the position map


def iterations_per_second(peer, n, new_priorities, repeats):
    """The timed loop, the same for every peer; best of `repeats`."""
    best = float("inf")
    step = 0
    for _ in range(repeats):
        start = time.perf_counter()
        for priorities in new_priorities:
            peer.add(step % n)
            ids, weights = peer.sample()
            peer.update_priorities(ids, priorities)
            step += 1
        best = min(best, time.perf_counter() - start)
    return len(new_priorities) / best


def sort_seconds(n, repeats, rng):
    """Full sort of an n-entry heap in heap (not sorted) order; best of `repeats`."""
    heap = RankBasedHeap(n, alpha=ALPHA, batch_size=BATCH)
    for transition_id in range(n):
        heap.add(transition_id)
    best = float("inf")
    for _ in range(repeats):
        heap.update_priorities(np.arange(n), rng.random(n))
        start = time.perf_counter()
        heap.sort()
        best = min(best, time.perf_counter() - start)
    return best


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="short run (noisier)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    args = parser.parse_args()
    iterations, python_iterations, repeats = (5_000, 500, 1) if args.quick else (30_000, 2_000, 3)

    peers = [ReplayExtPeer, CpprbPeer, PythonPeer]
    try:
        import cpprb  # noqa: F401
    except ImportError:
        print("cpprb is not installed (pip install cpprb): skipping that peer")
        peers.remove(CpprbPeer)

    rng = np.random.default_rng(0)
    rows = []
    for n in args.sizes:
        priorities = rng.random(n)
        results = {}
        for peer_class in peers:
            count = python_iterations if peer_class is PythonPeer else iterations
            new_priorities = np.abs(rng.normal(size=(count, BATCH)))  # |TD errors|
            peer = peer_class(n, priorities)
            results[peer_class] = iterations_per_second(peer, n, new_priorities, repeats)
            del peer
        for peer_class, rate in results.items():
            ratio = f"{rate / results[CpprbPeer]:.2f}x" if CpprbPeer in results else "-"
            rows.append((f"{n:,}", peer_class.name, f"{rate:,.0f}", ratio))

    print(f"add 1 + sample {BATCH} (with weights) + update {BATCH}, alpha={ALPHA}, beta={BETA}, "
          f"{iterations:,} iterations ({python_iterations:,} pure Python), best of {repeats}")
    print("| N | structure | iterations/s | vs cpprb |")
    print("|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print(f"full sort() of a 1,000,000 heap: {sort_seconds(1_000_000, repeats, rng):.3f} s")


if __name__ == "__main__":
    main()
