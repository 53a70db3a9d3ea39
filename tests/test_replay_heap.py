"""replay_ext.RankBasedHeap as a data structure: heap order, position map, differential tests
against the pure-Python models in reference_rank_heap.py, max priority, re-add, the deprecated
update alias, state_dict / from_state_dict and pickling."""
import copy
import io
import pathlib
import pickle
import re
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reference_rank_heap import PyRankHeap, SortedReference, sort_key
from replay_ext import RankBasedHeap, Sample


def assert_valid_heap(heap):
    """Every parent comes before its children; position() agrees with the array."""
    ids, priorities = heap.heap_ids(), heap.heap_priorities()
    assert len(ids) == len(priorities) == len(heap)
    for slot in range(1, len(ids)):
        parent = (slot - 1) // 2
        assert sort_key(priorities[parent], ids[parent]) < sort_key(priorities[slot], ids[slot])
    for slot, transition_id in enumerate(ids):
        assert heap.position(int(transition_id)) == slot
        assert heap.priority(int(transition_id)) == priorities[slot]
    absent = set(range(heap.capacity)) - set(ids.tolist())
    assert all(heap.position(i) == -1 for i in absent)


def assert_same_as_python(heap, model):
    assert heap.heap_ids().tolist() == [entry[1] for entry in model.heap]
    assert heap.heap_priorities().tolist() == [entry[0] for entry in model.heap]


def run_random_ops(seed, capacity=64, steps=400):
    """Random add / update / sort on the C++ heap and both Python models, checked each step."""
    rng = np.random.default_rng(seed)
    heap, model = RankBasedHeap(capacity, batch_size=4), PyRankHeap(capacity)
    reference = SortedReference()
    for _ in range(steps):
        op = rng.integers(10)
        if op < 4 or len(heap) == 0:
            transition_id = int(rng.integers(capacity))
            for structure in (heap, model, reference):
                structure.add(transition_id)
        elif op < 9:
            present = heap.heap_ids()
            ids = rng.choice(present, size=int(rng.integers(1, 6)))
            priorities = rng.exponential(size=len(ids)) * rng.choice([1.0, 0.0])  # 0 makes ties
            for structure in (heap, model, reference):
                structure.update_priorities(ids, priorities)
        else:
            heap.sort()
            model.sort()
            assert heap.heap_ids().tolist() == reference.sorted_ids()
        assert_same_as_python(heap, model)
        assert heap.max_priority == reference.max_priority
    assert_valid_heap(heap)
    heap.sort()
    assert heap.heap_ids().tolist() == reference.sorted_ids()


def test_hand_computed_sift_sequence():
    heap = RankBasedHeap(10, batch_size=2)
    for transition_id in range(4):
        heap.add(transition_id)
    # All at priority 1.0: ties by id -> [0, 1, 2, 3].
    assert heap.heap_ids().tolist() == [0, 1, 2, 3]
    heap.update_priorities(np.array([0, 1, 2, 3]), np.array([0.1, 0.5, 0.3, 2.0]))
    # 0 -> 0.1 sinks past 1 and 3: [1, 3, 2, 0]; 1 -> 0.5 sinks past 2: [2, 3, 1, 0];
    # 2 -> 0.3 sinks past 3 only (0 has 0.1): [3, 2, 1, 0]; 3 -> 2.0 stays at the root.
    assert heap.heap_ids().tolist() == [3, 2, 1, 0]
    assert heap.heap_priorities().tolist() == [2.0, 0.3, 0.5, 0.1]  # a heap, not sorted
    heap.sort()
    assert heap.heap_ids().tolist() == [3, 1, 2, 0]
    assert [heap.position(i) for i in range(5)] == [3, 1, 2, 0, -1]


def test_ties_break_by_smaller_id():
    heap = RankBasedHeap(8, batch_size=1)
    for transition_id in (5, 2, 7, 0):
        heap.add(transition_id)
    heap.sort()
    assert heap.heap_ids().tolist() == [0, 2, 5, 7]


@pytest.mark.parametrize("seed", range(5))
def test_random_ops_match_python_models(seed):
    run_random_ops(seed)


@settings(max_examples=40, deadline=None)
@given(
    ops=st.lists(
        st.one_of(
            st.tuples(st.just("add"), st.integers(0, 19)),
            st.tuples(st.just("update"), st.integers(0, 19), st.floats(0.0, 1e6)),
            st.tuples(st.just("sort")),
        ),
        max_size=60,
    )
)
def test_hypothesis_op_sequences(ops):
    heap, model, reference = RankBasedHeap(20, batch_size=1), PyRankHeap(20), SortedReference()
    for op in ops:
        if op[0] == "add":
            for structure in (heap, model, reference):
                structure.add(op[1])
        elif op[0] == "update" and heap.position(op[1]) >= 0:
            for structure in (heap, model, reference):
                structure.update_priorities([op[1]], [op[2]])
        elif op[0] == "sort":
            heap.sort()
            model.sort()
            assert heap.heap_ids().tolist() == reference.sorted_ids()
        assert_same_as_python(heap, model)
    assert_valid_heap(heap)
    assert heap.max_priority == reference.max_priority


def test_max_priority():
    heap = RankBasedHeap(10, batch_size=1)
    assert heap.max_priority == 1.0  # empty
    heap.add(0)
    heap.add(1)
    heap.update_priorities([0, 1], [4.0, 0.5])
    assert heap.max_priority == 4.0
    heap.add(2)
    assert heap.priority(2) == 4.0
    heap.update_priorities([0, 2], [0.25, 0.0])
    assert heap.max_priority == 0.5  # the current maximum, not the largest ever seen


def test_re_add_existing_id_gets_max_priority():
    heap = RankBasedHeap(10, batch_size=1)
    for transition_id in range(6):
        heap.add(transition_id)
    heap.update_priorities(np.arange(6), np.array([6.0, 5.0, 4.0, 3.0, 2.0, 1.0]))
    heap.sort()
    assert heap.position(5) == 5
    heap.add(5)  # ring-buffer overwrite of slot 5
    assert len(heap) == 6
    assert heap.priority(5) == 6.0
    # Sifts up past id 2 (priority 4.0) to slot 2; it ties with id 0 at the root, 0 < 5 stays.
    assert heap.position(5) == 2 and heap.position(2) == 5
    assert_valid_heap(heap)


def test_update_with_repeated_id_keeps_last_value():
    heap = RankBasedHeap(4, batch_size=1)
    heap.add(0)
    heap.update_priorities([0, 0], [3.0, 2.0])
    assert heap.priority(0) == 2.0


def test_sort_of_large_heap_is_sorted():
    rng = np.random.default_rng(3)
    heap = RankBasedHeap(5000, batch_size=32)
    for transition_id in range(5000):
        heap.add(transition_id)
    td_errors = rng.exponential(size=5000).round(2)  # many ties
    heap.update_priorities(np.arange(5000), td_errors)
    heap.sort()
    expected = sorted(range(5000), key=lambda i: sort_key(td_errors[i], i))
    assert heap.heap_ids().tolist() == expected
    assert_valid_heap(heap)


def npz_round_trip(heap):
    """What the trainer's resume file does: the state in a .npz, loaded without pickle."""
    buffer = io.BytesIO()
    np.savez(buffer, **heap.state_dict())
    buffer.seek(0)
    with np.load(buffer, allow_pickle=False) as arrays:
        return RankBasedHeap.from_state_dict(dict(arrays))


def pickle_round_trips():
    return [lambda heap, p=protocol: pickle.loads(pickle.dumps(heap, protocol=p))
            for protocol in range(2, pickle.HIGHEST_PROTOCOL + 1)]


@pytest.mark.parametrize("duplicate", [
    lambda heap: RankBasedHeap.from_state_dict(heap.state_dict()), npz_round_trip,
    copy.deepcopy, copy.copy, *pickle_round_trips()])
def test_copies_give_identical_future_samples(duplicate):
    heap = RankBasedHeap(100, alpha=0.6, batch_size=8, seed=11)
    for transition_id in range(100):
        heap.add(transition_id)
    heap.update_priorities(np.arange(100), np.linspace(0.0, 3.0, 100))
    heap.sample(0.4)  # advance the RNG so the copy must carry its state
    clone = duplicate(heap)
    assert clone is not heap
    assert (clone.capacity, clone.alpha, clone.batch_size) == (100, 0.6, 8)
    assert clone.heap_ids().tolist() == heap.heap_ids().tolist()
    for _ in range(5):
        batch, clone_batch = heap.sample(0.5), clone.sample(0.5)
        for name in Sample._fields:
            assert getattr(batch, name).tolist() == getattr(clone_batch, name).tolist(), name
        heap.update_priorities(batch.ids, batch.weights)
        clone.update_priorities(batch.ids, batch.weights)
    assert clone.heap_priorities().tolist() == heap.heap_priorities().tolist()


def test_state_dict_holds_only_plain_values():
    heap = RankBasedHeap(10, alpha=0.5, batch_size=2, seed=4)
    for transition_id in (3, 1, 4):
        heap.add(transition_id)
    heap.update_priorities([1, 4], [2.0, 0.5])
    state = heap.state_dict()
    assert list(state) == ["format", "capacity", "alpha", "batch_size", "ids", "priorities",
                           "rng_state"]
    assert (state["format"], state["capacity"], state["alpha"], state["batch_size"]) == (
        1, 10, 0.5, 2)
    assert [type(state[key]) for key in ("format", "capacity", "alpha", "batch_size")] == [
        int, int, float, int]
    # Heap-array order: 1 (2.0) at the root, then 3 (1.0), then 4 (0.5).
    assert state["ids"].dtype == np.int64 and state["ids"].tolist() == [1, 3, 4]
    assert state["priorities"].dtype == np.float64
    assert state["priorities"].tolist() == [2.0, 1.0, 0.5]
    assert isinstance(state["rng_state"], str)
    assert state["ids"] is not heap.state_dict()["ids"]  # a copy, not a view of the heap


def test_from_state_dict_accepts_numpy_scalars():
    state = RankBasedHeap(6, batch_size=2, seed=1).state_dict()
    state.update(capacity=np.int32(6), alpha=np.float32(0.5), batch_size=np.array(2),
                 format=np.int64(1), rng_state=np.str_(state["rng_state"]))
    clone = RankBasedHeap.from_state_dict(state)
    assert (clone.capacity, clone.alpha, clone.batch_size, len(clone)) == (6, 0.5, 2, 0)


def test_pickle_of_empty_heap():
    clone = pickle.loads(pickle.dumps(RankBasedHeap(5, batch_size=2)))
    assert len(clone) == 0 and clone.max_priority == 1.0
    clone.add(4)
    assert clone.heap_ids().tolist() == [4]


def test_update_priorities_accepts_lists_ints_and_empty_input():
    heap = RankBasedHeap(5, batch_size=1)
    for transition_id in range(3):
        heap.add(transition_id)
    heap.update_priorities([2, 0], [3, 2])  # Python ints, integer priorities
    heap.update_priorities(np.array([1], dtype=np.uint8), np.array([0.5], dtype=np.float32))
    heap.update_priorities([], [])
    assert [heap.priority(i) for i in range(3)] == [2.0, 0.5, 3.0]


def test_deprecated_update_sets_the_magnitudes_and_warns():
    heap, expected = RankBasedHeap(8, batch_size=1), RankBasedHeap(8, batch_size=1)
    for transition_id in range(8):
        heap.add(transition_id)
        expected.add(transition_id)
    td_errors = np.array([0.5, -3.0, 0.0, -0.0, 2.0, -1.5, 7.0, -7.0])
    with pytest.warns(DeprecationWarning, match=r"use update_priorities\(ids, np.abs"):
        heap.update(np.arange(8), td_errors)
    expected.update_priorities(np.arange(8), np.abs(td_errors))
    assert heap.heap_ids().tolist() == expected.heap_ids().tolist()
    # By hand: 0 (0.5) sinks to slot 7, 2 and 3 (0.0) to slots 5 and 4, 6 and 7 (7.0) rise to
    # the root and slot 1 (7 stops below 6: equal priority, larger id).
    assert heap.heap_ids().tolist() == [6, 7, 1, 4, 3, 2, 5, 0]
    assert heap.heap_priorities().tolist() == [7.0, 7.0, 3.0, 2.0, 0.0, 0.0, 1.5, 0.5]


def test_threads_sharing_one_heap_keep_it_valid():
    # update/sample/sort release the GIL; the heap's mutex must keep concurrent callers apart.
    heap = RankBasedHeap(2000, batch_size=32, seed=1)
    for transition_id in range(2000):
        heap.add(transition_id)

    def work(seed):
        rng = np.random.default_rng(seed)
        for step in range(300):
            heap.update_priorities(heap.sample(0.5).ids, rng.exponential(size=32))
            if step % 100 == 0:
                heap.sort()

    threads = [threading.Thread(target=work, args=(seed,)) for seed in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert_valid_heap(heap)


def test_readme_example_runs(tmp_path, monkeypatch):
    readme = pathlib.Path(__file__).resolve().parents[1] / "replay_ext" / "README.md"
    example = re.search(r"```python\n(.*?)```", readme.read_text(), re.S).group(1)
    monkeypatch.chdir(tmp_path)  # it writes heap.npz
    exec(compile(example, str(readme), "exec"), {})
    assert (tmp_path / "heap.npz").exists()
