"""Rank-based prioritized experience replay (Schaul et al. 2016, appendix B2) in C++.

The trainer stores transitions in a ring buffer of `capacity` slots; this module only decides
which slot ids to replay. `RankBasedHeap` keeps a binary max-heap of (priority = |TD error|, id)
as an array and uses it as an approximation of the sorted order: array slot s plays rank s + 1.
Heap order: higher priority first, ties broken by the smaller id. A position map id -> slot
gives O(log N) updates. New ids (and overwritten ones) get the current max priority, so they
rank at the top and are replayed soon; `sort()` repairs the approximation exactly.

Sampling: P(rank r) = r^-alpha / sum_{i<=N} i^-alpha. The probability mass is cut into
batch_size segments of equal mass and one rank is drawn from each, so the marginal
distribution over ranks is exactly P. `sample(beta)` returns `Sample(ids, weights, ranks)`;
the importance weights are (N P(i))^-beta normalised by the batch maximum, i.e.
(rank / max rank in batch)^(alpha beta): the largest is exactly 1. The trainer's
`importance_weights` (dqn_racer.py) is a deliberate Python copy of this formula for the
exercise; tests check both agree (tests/test_dqn_per_math.py).

`state_dict()` gives the whole heap as plain values (numpy arrays, ints, a float, a str) and
`RankBasedHeap.from_state_dict(state)` rebuilds it, checking every entry; the rebuilt heap
samples exactly as the original would. Pickling (protocol 2 or higher) is built on them.

update_priorities(), sample() and sort() release the GIL; an internal mutex makes a heap safe
to share between threads. Bad input raises ValueError; an id outside [0, capacity) raises
IdOutOfRangeError, which is both an IndexError and a ValueError. See README.md.

The extension is optional in setup.py: built without a compiler, importing this package raises
ImportError saying how to get it (the trainer says it in one line for --prioritized).
"""
try:
    from ._rank_heap import IdOutOfRangeError, RankBasedHeap, Sample
except ImportError as error:  # the install found no C++17 compiler and left the heap out
    raise ImportError(
        "the compiled heap replay_ext._rank_heap is missing (the install found no C++17 "
        "compiler): install one (Linux: g++; macOS: xcode-select --install; Windows: Visual "
        "Studio Build Tools) and run pip install -e . again") from error

__all__ = ["RankBasedHeap", "Sample", "IdOutOfRangeError"]
