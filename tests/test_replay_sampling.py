"""replay_ext.RankBasedHeap sampling: segment boundaries, the marginal rank distribution,
one draw per segment, the Sample it returns, importance weights, small and growing heaps."""
import numpy as np
import pytest

from reference_rank_heap import segment_boundaries
from replay_ext import RankBasedHeap, Sample


def filled_heap(n, capacity=None, alpha=0.7, batch_size=32, seed=0):
    heap = RankBasedHeap(capacity or n, alpha=alpha, batch_size=batch_size, seed=seed)
    for transition_id in range(n):
        heap.add(transition_id)
    heap.update_priorities(np.arange(n), np.random.default_rng(seed).exponential(size=n))
    return heap


def numpy_boundaries(n, k, alpha):
    """Rank holding each cut j/k of the mass: the first r with S(r) >= cut (S(0) = 0)."""
    sums = np.cumsum(np.arange(1, n + 1, dtype=np.float64) ** -alpha)
    cuts = sums[-1] * np.arange(k + 1) / k
    bounds = np.searchsorted(sums, cuts, side="left") + 1
    bounds[0], bounds[-1] = 1, n
    return bounds


def probabilities(n, alpha):
    mass = np.arange(1, n + 1, dtype=np.float64) ** -alpha
    return mass / mass.sum()


def test_boundaries_by_hand():
    # alpha = 1, N = 4, k = 2: S(1..4) = 1, 1.5, 1.833, 2.083. The cut at half the mass,
    # 1.042, lies in rank 2 (S(1) = 1 < 1.042 <= S(2) = 1.5): segment 0 draws ranks 1..2,
    # segment 1 draws ranks 2..4 (rank 2 straddles the cut, both segments can draw it).
    assert filled_heap(4, capacity=10, alpha=1.0, batch_size=2).segment_boundaries().tolist() == [
        1, 2, 4,
    ]
    # alpha = 0 (uniform), N = 8, k = 4: S(r) = r, cuts 2, 4, 6 fall on rank ends.
    assert filled_heap(8, alpha=0.0, batch_size=4).segment_boundaries().tolist() == [1, 2, 4, 6, 8]


@pytest.mark.parametrize("n, k, alpha", [(32, 32, 0.7), (33, 32, 0.7), (100, 8, 0.5),
                                         (1000, 32, 0.7), (5000, 32, 1.0), (64, 16, 0.0)])
def test_boundaries_match_numpy_and_reference(n, k, alpha):
    bounds = filled_heap(n, alpha=alpha, batch_size=k).segment_boundaries()
    assert bounds.dtype == np.int64 and bounds.shape == (k + 1,)
    assert bounds.tolist() == numpy_boundaries(n, k, alpha).tolist()
    assert bounds.tolist() == segment_boundaries(n, k, alpha)
    assert np.all(np.diff(bounds) >= 0)


def chi_square_critical_value(dof):
    """Upper 0.1% point of chi-square(dof) by Wilson-Hilferty (z_0.999 = 3.0902)."""
    h = 2.0 / (9.0 * dof)
    return dof * (1.0 - h + 3.0902 * np.sqrt(h)) ** 3


def test_chi_square_critical_value_known_answer():
    # Tables: chi-square(49) 0.999 quantile = 85.35; (9) = 27.88.
    assert chi_square_critical_value(49) == pytest.approx(85.35, abs=0.2)
    assert chi_square_critical_value(9) == pytest.approx(27.88, abs=0.3)


@pytest.mark.parametrize("n, k", [(50, 8), (10, 8)])  # (10, 8): segments share ranks
def test_marginal_rank_distribution_is_p(n, k):
    batches = 20000
    heap = filled_heap(n, alpha=0.7, batch_size=k, seed=5)
    counts = np.zeros(n)
    for _ in range(batches):
        np.add.at(counts, heap.sample(0.5).ranks - 1, 1)
    expected = batches * k * probabilities(n, 0.7)
    chi_square = np.sum((counts - expected) ** 2 / expected)
    # Stratification lowers the variance below multinomial, so this bound is conservative.
    assert chi_square < chi_square_critical_value(n - 1)
    # The test has power: a slightly wrong alpha is rejected by far.
    wrong = batches * k * probabilities(n, 0.65)
    assert np.sum((counts - wrong) ** 2 / wrong) > 5 * chi_square_critical_value(n - 1)


def test_one_draw_per_segment_in_segment_order():
    heap = filled_heap(1000, batch_size=32, seed=2)
    bounds = heap.segment_boundaries()
    array_ids = heap.heap_ids()
    for _ in range(200):
        batch = heap.sample(0.4)
        assert type(batch) is Sample and Sample._fields == ("ids", "weights", "ranks")
        ids, weights, ranks = batch
        assert ids.dtype == np.int64 and weights.dtype == np.float32 and ranks.dtype == np.int64
        assert ids.shape == weights.shape == ranks.shape == (32,)
        assert np.all(bounds[:-1] <= ranks) and np.all(ranks <= bounds[1:])
        assert ids.tolist() == array_ids[ranks - 1].tolist()


@pytest.mark.parametrize("alpha, beta", [(0.7, 0.4), (0.7, 1.0), (1.0, 0.5), (0.0, 0.8),
                                         (0.5, 0.0)])
def test_weights_match_formula(alpha, beta):
    n = 500
    heap = filled_heap(n, alpha=alpha, batch_size=16, seed=4)
    p = probabilities(n, alpha)
    for _ in range(20):
        _, weights, ranks = heap.sample(beta)
        raw = (n * p[ranks - 1]) ** -beta
        np.testing.assert_allclose(weights, raw / raw.max(), rtol=1e-6)
        np.testing.assert_allclose(weights, (ranks / ranks.max()) ** (alpha * beta), rtol=1e-6)
        assert weights.max() == 1.0


def test_works_at_n_equal_batch_size_and_while_growing():
    k = 32
    heap = RankBasedHeap(200, batch_size=k, seed=1)
    for transition_id in range(k - 1):
        heap.add(transition_id)
    with pytest.raises(ValueError, match="only 31"):
        heap.sample(0.5)
    for n in range(k, 200):
        heap.add(n - 1)
        assert len(heap) == n
        bounds = heap.segment_boundaries()
        assert bounds.tolist() == segment_boundaries(n, k, 0.7)  # refreshed, never stale
        _, weights, ranks = heap.sample(0.5)
        assert np.all(bounds[:-1] <= ranks) and np.all(ranks <= bounds[1:])
        assert 1 <= ranks.min() and ranks.max() <= n and weights.max() == 1.0


def test_boundaries_refresh_after_growth():
    heap = filled_heap(32, capacity=1000, batch_size=32)
    small = heap.segment_boundaries().tolist()
    assert small[-1] == 32 and small.count(1) > 1  # several segments share rank 1
    for transition_id in range(32, 1000):
        heap.add(transition_id)
    grown = heap.segment_boundaries().tolist()
    assert grown == segment_boundaries(1000, 32, 0.7) and grown != small
    assert grown[-1] == 1000


def test_single_slot_heap():
    heap = RankBasedHeap(1, batch_size=1)
    heap.add(0)
    batch = heap.sample(1.0)
    assert (batch.ids.tolist(), batch.weights.tolist(), batch.ranks.tolist()) == ([0], [1.0], [1])
    assert heap.segment_boundaries().tolist() == [1, 1]


def test_same_seed_same_samples_other_seed_differs():
    draws = [filled_heap(300, seed=0).sample(0.5).ids.tolist() for _ in range(2)]
    other = RankBasedHeap(300, seed=1)
    for transition_id in range(300):
        other.add(transition_id)
    other.update_priorities(np.arange(300), np.random.default_rng(0).exponential(size=300))
    assert draws[0] == draws[1]
    assert other.sample(0.5).ids.tolist() != draws[0]
