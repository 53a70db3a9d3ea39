"""Every bad input to replay_ext.RankBasedHeap raises a clear exception naming the value, and
leaves the heap unchanged."""
import numpy as np
import pytest

from replay_ext import IdOutOfRangeError, RankBasedHeap


@pytest.fixture
def heap():
    heap = RankBasedHeap(10, batch_size=4)
    for transition_id in range(6):
        heap.add(transition_id)
    heap.update(np.arange(6), np.linspace(0.0, 1.0, 6))
    return heap


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(capacity=0), "capacity must be > 0, got 0"),
        (dict(capacity=-5), "capacity must be > 0, got -5"),
        (dict(capacity=10, batch_size=0), "batch_size must be > 0, got 0"),
        (dict(capacity=10, batch_size=-1), "batch_size must be > 0, got -1"),
        (dict(capacity=10, batch_size=11), "batch_size 11 > capacity 10"),
        (dict(capacity=10, batch_size=2, alpha=1.5), r"alpha must be in \[0, 1\], got 1.5"),
        (dict(capacity=10, batch_size=2, alpha=-0.1), r"alpha must be in \[0, 1\], got -0.1"),
        (dict(capacity=10, batch_size=2, alpha=float("nan")), "alpha .* got nan"),
        (dict(capacity=10, batch_size=2, seed=-1), "seed must be >= 0, got -1"),
    ],
)
def test_bad_constructor_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RankBasedHeap(**kwargs)


@pytest.mark.parametrize("bad_id", [10, -1, 2**40])
def test_add_id_out_of_range(heap, bad_id):
    with pytest.raises(IdOutOfRangeError, match=rf"id = {bad_id} is out of range \[0, 10\)"):
        heap.add(bad_id)
    assert issubclass(IdOutOfRangeError, IndexError) and issubclass(IdOutOfRangeError, ValueError)


@pytest.mark.parametrize(
    "ids, td_errors, error, message",
    [
        ([1, 2], [0.5, float("nan")], ValueError, r"td_errors\[1\] = nan \(id 2\) is not finite"),
        ([3], [float("inf")], ValueError, r"td_errors\[0\] = inf \(id 3\) is not finite"),
        ([3], [-float("inf")], ValueError, "= -inf"),
        ([1, 12], [0.5, 0.5], IdOutOfRangeError, r"ids\[1\] = 12 is out of range \[0, 10\)"),
        ([-2], [0.5], IdOutOfRangeError, r"ids\[0\] = -2 is out of range"),
        ([7], [0.5], ValueError, r"ids\[0\] = 7 is not in the heap"),
        ([1, 2], [0.5], ValueError, "same length, got 2 and 1"),
        (np.zeros((2, 1), np.int64), [0.5, 0.5], ValueError, "ids must be a 1-D array, got 2"),
        ([1], np.zeros((1, 1)), ValueError, "td_errors must be a 1-D array, got 2"),
        (3, 0.5, ValueError, "ids must be a 1-D array, got 0"),
        ([1.0], [0.5], ValueError, "ids must be integers, got dtype float64"),
        ([1], ["big"], ValueError, "td_errors must be real numbers, got dtype <U3"),
    ],
)
def test_bad_update_changes_nothing(heap, ids, td_errors, error, message):
    before = heap.heap_priorities().tolist(), heap.heap_ids().tolist()
    with pytest.raises(error, match=message):
        heap.update(ids, td_errors)
    assert (heap.heap_priorities().tolist(), heap.heap_ids().tolist()) == before


@pytest.mark.parametrize("beta", [-0.1, 1.5, float("nan")])
def test_bad_beta(heap, beta):
    with pytest.raises(ValueError, match=rf"beta must be in \[0, 1\], got {beta}"):
        heap.sample(beta)


def test_sampling_too_small_or_empty_heap():
    heap = RankBasedHeap(10, batch_size=4)
    with pytest.raises(ValueError, match="empty heap"):
        heap.sample(0.5)
    with pytest.raises(ValueError, match="empty heap"):
        heap.segment_boundaries()
    heap.add(0)
    with pytest.raises(ValueError, match="batch of 4 from a heap of only 1"):
        heap.sample(0.5)


def test_inspection_of_bad_ids(heap):
    with pytest.raises(IdOutOfRangeError, match="id = 10 is out of range"):
        heap.position(10)
    with pytest.raises(ValueError, match="id = 8 is not in the heap"):
        heap.priority(8)


def test_corrupt_pickle_state_is_rejected(heap):
    capacity, alpha, batch_size, ids, priorities, rng = heap.__getstate__()
    bad_states = [
        ((capacity, alpha, batch_size, ids[::-1].copy(), priorities[::-1].copy(), rng),
         "violate the heap order"),
        ((capacity, alpha, batch_size, np.array([1, 1]), np.array([1.0, 1.0]), rng), "id 1 twice"),
        ((capacity, alpha, batch_size, ids, priorities[:-1], rng), "6 ids but 5 priorities"),
        ((capacity, alpha, batch_size, ids, priorities, b"junk"), "unreadable RNG state"),
        ((capacity, alpha), "must have 6 items, got 2"),
    ]
    for state, message in bad_states:
        clone = RankBasedHeap.__new__(RankBasedHeap)
        with pytest.raises(ValueError, match=message):
            clone.__setstate__(state)
