"""Known answers for prioritized replay's importance-sampling weights, importance_weights(), and
agreement with the weights of the C++ heap (replay_ext) that PrioritizedReplay used to return."""
import pickle

import numpy as np
import pytest


def test_importance_weights_known_values(dqn):
    # (r / 7)^(0.7 * 0.5): the tutorial's worked example, section 8
    weights = dqn.importance_weights(np.array([1, 2, 4, 7]), 0.7, 0.5)
    assert weights == pytest.approx([0.506, 0.645, 0.822, 1.000], abs=1e-3), (
        "importance_weights must be (rank / max rank in the batch)^(alpha * beta)")
    assert weights.dtype == np.float32


def test_importance_weights_equal_the_definition(dqn):
    # w_i = (N P(i))^-beta / max_j w_j with P(i) = rank_i^-alpha / sum_k k^-alpha, N = 50
    n, alpha, beta = 50, 0.6, 0.8
    ranks = np.array([3, 1, 50, 17, 17, 8])
    p = np.arange(1, n + 1) ** -alpha
    p /= p.sum()
    w = (n * p[ranks - 1]) ** -beta
    assert dqn.importance_weights(ranks, alpha, beta) == pytest.approx(w / w.max(), rel=1e-6), (
        "importance_weights must equal (N P(i))^-beta normalised by the batch's largest weight")


def test_importance_weights_largest_is_one_and_beta_zero_is_uniform(dqn):
    ranks = np.array([5, 2, 9])
    assert dqn.importance_weights(ranks, 0.7, 1.0).max() == 1.0, (
        "the largest weight of every batch is exactly 1")
    assert np.all(dqn.importance_weights(ranks, 0.7, 0.0) == 1.0), (
        "beta = 0 means no correction: every weight is 1")


def test_importance_weights_reject_bad_ranks(dqn):
    with pytest.raises(ValueError, match="1-based"):
        dqn.importance_weights(np.array([0, 3]), 0.7, 0.5)


def test_importance_weights_match_the_cpp_heap(dqn):
    from replay_ext import RankBasedHeap

    heap = RankBasedHeap(200, alpha=0.7, batch_size=16, seed=3)
    for i in range(200):
        heap.add(i)
    heap.update_priorities(np.arange(200, dtype=np.int64),
                           np.abs(np.random.default_rng(0).normal(size=200)))
    for beta in (0.5, 0.75, 1.0):
        drawn = heap.sample(beta)
        assert dqn.importance_weights(drawn.ranks, heap.alpha, beta) == pytest.approx(
            drawn.weights, rel=1e-5), "importance_weights must equal the heap's own weights"


def test_prioritized_replay_returns_importance_weights_of_its_ranks(dqn):
    replay = dqn.PrioritizedReplay(64, (1, 1, 1), 1, seed=0, alpha=0.7, batch_size=8)
    replay.add(np.zeros((1, 1, 1), np.uint8), 0, 0.0, False, episode_start=True)
    for k in range(1, 64):
        replay.add(np.full((1, 1, 1), k, np.uint8), 0, 0.0, False, episode_start=False)
    replay.update_priorities(np.arange(1, 64), np.linspace(0.01, 5.0, 63))
    replay.heap.sort()
    reference = pickle.loads(pickle.dumps(replay.heap))  # the same heap and RNG state
    batch = replay.sample(8, beta=0.6)
    ids, heap_weights, ranks = reference.sample(0.6)
    assert np.array_equal(batch.ids, ids)
    assert batch.weights == pytest.approx(dqn.importance_weights(ranks, 0.7, 0.6)), (
        "PrioritizedReplay.sample must weight its batch with importance_weights of the ranks")
    assert batch.weights == pytest.approx(heap_weights, rel=1e-5), (
        "PrioritizedReplay's weights must equal the heap's: (rank / max rank)^(alpha * beta)")

