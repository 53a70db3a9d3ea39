"""Every bad input to replay_ext.RankBasedHeap raises a clear exception naming the value, and
leaves the heap unchanged; so does every bad state given to from_state_dict."""
import pickle

import numpy as np
import pytest

from replay_ext import IdOutOfRangeError, RankBasedHeap


@pytest.fixture
def heap():
    heap = RankBasedHeap(10, batch_size=4)
    for transition_id in range(6):
        heap.add(transition_id)
    heap.update_priorities(np.arange(6), np.linspace(0.0, 1.0, 6))
    return heap


def array_contents(heap):
    return heap.heap_priorities().tolist(), heap.heap_ids().tolist()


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
    "ids, priorities, error, message",
    [
        ([1, 2], [0.5, float("nan")], ValueError,
         r"priorities\[1\] = nan \(id 2\) is not a finite value >= 0"),
        ([3], [float("inf")], ValueError, r"priorities\[0\] = inf \(id 3\) is not a finite"),
        ([3], [-float("inf")], ValueError, r"priorities\[0\] = -inf"),
        ([1, 3], [0.5, -0.25], ValueError, r"priorities\[1\] = -0.25 \(id 3\) is not a finite"),
        ([1, 12], [0.5, 0.5], IdOutOfRangeError, r"ids\[1\] = 12 is out of range \[0, 10\)"),
        ([-2], [0.5], IdOutOfRangeError, r"ids\[0\] = -2 is out of range"),
        ([7], [0.5], ValueError, r"ids\[0\] = 7 is not in the heap"),
        ([1, 2], [0.5], ValueError, "ids and priorities must have the same length, got 2 and 1"),
        (np.zeros((2, 1), np.int64), [0.5, 0.5], ValueError, "ids must be a 1-D array, got 2"),
        ([1], np.zeros((1, 1)), ValueError, "priorities must be a 1-D array, got 2"),
        (3, 0.5, ValueError, "ids must be a 1-D array, got 0"),
        ([1.0], [0.5], ValueError, "ids must be integers, got dtype float64"),
        ([1], ["big"], ValueError, "priorities must be real numbers, got dtype <U3"),
    ],
)
def test_bad_update_priorities_changes_nothing(heap, ids, priorities, error, message):
    before = array_contents(heap)
    with pytest.raises(error, match=message):
        heap.update_priorities(ids, priorities)
    assert array_contents(heap) == before


@pytest.mark.parametrize(
    "td_errors, message",
    [
        ([0.5, float("nan")], r"\|td_errors\|\[1\] = nan \(id 2\) is not a finite value >= 0"),
        ([-float("inf"), 0.5], r"\|td_errors\|\[0\] = inf \(id 1\)"),
        ([0.5], "ids and td_errors must have the same length, got 2 and 1"),
    ],
)
def test_bad_deprecated_update_names_the_magnitudes(heap, td_errors, message):
    before = array_contents(heap)
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match=message):
        heap.update([1, 2], td_errors)
    assert array_contents(heap) == before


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


def changed(state, **entries):
    """A copy of state with some entries replaced (None removes the key)."""
    state = dict(state, **entries)
    return {key: value for key, value in state.items() if value is not None}


def bad_states(state):
    """(state, the message naming what is wrong) for every check of from_state_dict."""
    ids, priorities = state["ids"], state["priorities"]
    return [
        ([state], "state must be a dict, got list"),
        (changed(state, ids=None), "state is missing the key 'ids'"),
        (changed(state, seed=3), "state has an unknown key 'seed'"),
        (dict(state, **{"1": 2}), "state has an unknown key '1'"),
        (changed(state, format=2), r"state\['format'\] = 2: this replay_ext reads format 1 only"),
        (changed(state, format="1"), r"state\['format'\] must be an integer, got str '1'"),
        (changed(state, capacity=10.0), r"state\['capacity'\] must be an integer, got float 10.0"),
        (changed(state, capacity=True), r"state\['capacity'\] must be an integer, got bool"),
        (changed(state, capacity=np.array([10])), r"state\['capacity'\] must be an integer"),
        (changed(state, capacity=0), "capacity must be > 0, got 0"),
        (changed(state, capacity=4), "holds 6 entries, more than capacity 4"),
        (changed(state, alpha="0.7"), r"state\['alpha'\] must be a real number, got str"),
        (changed(state, alpha=float("nan")), r"alpha must be in \[0, 1\], got nan"),
        (changed(state, batch_size=11), "batch_size 11 > capacity 10"),
        (changed(state, rng_state=state["rng_state"].encode()),
         r"state\['rng_state'\] must be a str, got bytes"),
        (changed(state, rng_state="junk"), "unreadable RNG state"),
        (changed(state, rng_state=state["rng_state"] + " 5"), "unreadable RNG state"),
        (changed(state, ids=ids.reshape(2, 3)), r"state\['ids'\] must be a 1-D array, got 2"),
        (changed(state, ids=ids.astype(np.float64)),
         r"state\['ids'\] must be integers, got dtype float64"),
        (changed(state, priorities=priorities.astype(np.int64)),
         r"state\['priorities'\] must be floats, got dtype int64"),
        (changed(state, priorities=priorities[:-1]), "state has 6 ids but 5 priorities"),
        (changed(state, ids=np.where(ids == ids[3], 12, ids)),
         r"state ids\[3\] = 12 is out of range \[0, 10\)"),
        (changed(state, ids=np.where(ids == ids[4], ids[1], ids)),
         rf"state ids\[4\] = {ids[1]} repeats an earlier id"),
        (changed(state, priorities=np.where(ids == ids[2], -1.0, priorities)),
         r"state priorities\[2\] = -1 is not a finite value >= 0"),
        (changed(state, priorities=np.where(ids == ids[5], np.inf, priorities)),
         r"state priorities\[5\] = inf is not a finite"),
        (changed(state, ids=ids[::-1].copy(), priorities=priorities[::-1].copy()),
         "violate the heap order at slot 1"),
    ]


def test_bad_states_are_refused_by_name(heap):
    state = heap.state_dict()
    for bad_state, message in bad_states(state):
        with pytest.raises(ValueError, match=message):
            RankBasedHeap.from_state_dict(bad_state)
    assert RankBasedHeap.from_state_dict(state).heap_ids().tolist() == state["ids"].tolist()


@pytest.mark.parametrize("protocol", [0, 1])
def test_old_pickle_protocols_are_refused(heap, protocol):
    with pytest.raises(pickle.PicklingError,
                       match=f"protocol {protocol}: use protocol 2 or higher"):
        pickle.dumps(heap, protocol=protocol)
