"""Pure-Python models of replay_ext.RankBasedHeap.

SortedReference: the obvious, slow version (a fully sorted list) for differential tests: after
    sort() the C++ heap array must equal its order exactly.
PyRankHeap: the same binary-heap algorithm as rank_heap.hpp, line for line, in pure Python.
    Tests compare its array with the C++ one after every operation; bench/bench_replay.py times
    it as the pure-Python peer.

Both use the order of rank_heap.hpp: higher priority first, ties by the smaller id.
"""
import bisect
import random

from replay_ext import Sample


def sort_key(priority, transition_id):
    """Ascending sort key of the heap order."""
    return (-priority, transition_id)


def prefix_mass(n, alpha):
    """[S(0), ..., S(n)] with S(r) = sum_{i<=r} i^-alpha, summed in the C++ order."""
    sums = [0.0]
    for rank in range(1, n + 1):
        sums.append(sums[-1] + rank ** -alpha)
    return sums


def segment_boundaries(n, batch_size, alpha):
    """Rank holding each cut j/k of the mass (S(r-1) < cut <= S(r)); [0] = 1, [k] = n."""
    sums = prefix_mass(n, alpha)
    bounds = [1]
    for j in range(1, batch_size):
        cut = sums[n] * j / batch_size
        bounds.append(bisect.bisect_left(sums, cut, 1, n + 1))
    bounds.append(n)
    return bounds


class SortedReference:
    """Priorities in a dict; the sorted order is recomputed from scratch when asked."""

    def __init__(self):
        self.priorities = {}

    def __len__(self):
        return len(self.priorities)

    @property
    def max_priority(self):
        return max(self.priorities.values(), default=1.0)

    def add(self, transition_id):
        self.priorities[transition_id] = self.max_priority

    def update_priorities(self, ids, priorities):
        for transition_id, priority in zip(ids, priorities):
            self.priorities[int(transition_id)] = float(priority)

    def sorted_ids(self):
        return sorted(self.priorities, key=lambda i: sort_key(self.priorities[i], i))


class PyRankHeap:
    """rank_heap.hpp in pure Python: array heap of [priority, id], position map, stratified
    sampling over cached prefix sums (random.Random instead of mt19937_64)."""

    def __init__(self, capacity, alpha=0.7, batch_size=32, seed=0):
        self.capacity, self.alpha, self.batch_size = capacity, alpha, batch_size
        self.heap = []  # [priority, id] per slot
        self.position = [-1] * capacity
        self.sums = prefix_mass(capacity, alpha)
        self.boundaries, self.boundaries_size = None, -1
        self.rng = random.Random(seed)

    def __len__(self):
        return len(self.heap)

    @property
    def max_priority(self):
        return self.heap[0][0] if self.heap else 1.0

    def add(self, transition_id):
        priority = self.max_priority
        slot = self.position[transition_id]
        if slot < 0:
            slot = len(self.heap)
            self.heap.append([priority, transition_id])
            self.position[transition_id] = slot
        self.heap[slot][0] = priority
        self._sift_up(slot)

    def update_priorities(self, ids, priorities):
        for transition_id, priority in zip(ids, priorities):
            slot = self.position[int(transition_id)]
            old = self.heap[slot][0]
            self.heap[slot][0] = float(priority)
            if self._before(self.heap[slot], [old, int(transition_id)]):
                self._sift_up(slot)
            else:
                self._sift_down(slot)

    def sort(self):
        self.heap.sort(key=lambda entry: sort_key(*entry))
        for slot, (_, transition_id) in enumerate(self.heap):
            self.position[transition_id] = slot

    def segment_boundaries(self):
        if self.boundaries_size != len(self.heap):
            self.boundaries = segment_boundaries(len(self.heap), self.batch_size, self.alpha)
            self.boundaries_size = len(self.heap)
        return self.boundaries

    def sample(self, beta):
        """Sample(ids, weights, ranks) of lists: one rank per segment."""
        bounds = self.segment_boundaries()
        total, k = self.sums[len(self.heap)], self.batch_size
        ranks = []
        for j in range(k):
            u = total * (j + self.rng.random()) / k
            rank = bisect.bisect_left(self.sums, u, bounds[j], bounds[j + 1] + 1)
            ranks.append(min(rank, bounds[j + 1]))
        max_rank = max(ranks)
        weights = [(rank / max_rank) ** (self.alpha * beta) for rank in ranks]
        return Sample([self.heap[rank - 1][1] for rank in ranks], weights, ranks)

    @staticmethod
    def _before(a, b):
        return a[0] > b[0] or (a[0] == b[0] and a[1] < b[1])

    def _place(self, slot, entry):
        self.heap[slot] = entry
        self.position[entry[1]] = slot

    def _sift_up(self, slot):
        moving = self.heap[slot]
        while slot > 0:
            parent = (slot - 1) // 2
            if not self._before(moving, self.heap[parent]):
                break
            self._place(slot, self.heap[parent])
            slot = parent
        self._place(slot, moving)

    def _sift_down(self, slot):
        moving, n = self.heap[slot], len(self.heap)
        while True:
            child = 2 * slot + 1
            if child >= n:
                break
            if child + 1 < n and self._before(self.heap[child + 1], self.heap[child]):
                child += 1
            if not self._before(self.heap[child], moving):
                break
            self._place(slot, self.heap[child])
            slot = child
        self._place(slot, moving)
