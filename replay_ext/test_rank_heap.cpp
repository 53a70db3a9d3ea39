// Standalone test of rank_heap.hpp (no Python): heap and position-map invariants after random
// operations, sort order, sampling ranges, weights, the fast rank lookup against the obvious
// one, restore and bad input. Exit status 0 = all passed.
//   g++ -std=c++17 -O1 -Wall -Wextra -I replay_ext replay_ext/test_rank_heap.cpp -o test_rank_heap
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>
#include <vector>

#include "rank_heap.hpp"

using rank_heap::RankHeap;

static int failures = 0;

#define CHECK(condition)                                                       \
    do {                                                                       \
        if (!(condition)) {                                                    \
            std::printf("FAIL %s:%d: %s\n", __FILE__, __LINE__, #condition);   \
            ++failures;                                                        \
        }                                                                      \
    } while (0)

// Every parent comes before its children and position() agrees with the array.
static void check_invariants(const RankHeap& heap) {
    const auto& entries = heap.entries();
    for (size_t slot = 1; slot < entries.size(); ++slot)
        CHECK(!rank_heap::comes_before(entries[slot], entries[(slot - 1) / 2]));
    int64_t present = 0;
    for (int64_t id = 0; id < heap.capacity(); ++id) {
        const int64_t slot = heap.position(id);
        if (slot < 0) continue;
        ++present;
        CHECK(slot < heap.size() && entries[slot].id == id);
    }
    CHECK(present == heap.size());
}

template <typename Exception, typename Call>
static void check_throws(Call call) {
    try {
        call();
        CHECK(!"expected an exception");
    } catch (const Exception&) {
    }
}

static void test_random_operations() {
    const int64_t capacity = 200, batch = 8;
    RankHeap heap(capacity, 0.7, batch, 1);
    std::mt19937_64 rng(2);
    std::uniform_real_distribution<double> priority(0.0, 3.0);
    for (int step = 0; step < 3000; ++step) {
        heap.add(static_cast<int64_t>(rng() % capacity));
        CHECK(heap.max_priority() == heap.entries()[0].priority);
        if (heap.size() >= batch) {
            std::vector<int64_t> ids(batch), ranks(batch);
            std::vector<float> weights(batch);
            heap.sample(0.5, ids.data(), weights.data(), ranks.data());
            const auto& bounds = heap.segment_boundaries();
            float max_weight = 0.0f;
            for (int64_t j = 0; j < batch; ++j) {
                CHECK(bounds[j] <= ranks[j] && ranks[j] <= bounds[j + 1]);
                CHECK(heap.entries()[ranks[j] - 1].id == ids[j]);
                CHECK(weights[j] > 0.0f && weights[j] <= 1.0f);
                max_weight = std::max(max_weight, weights[j]);
            }
            CHECK(max_weight == 1.0f);
            std::vector<double> priorities(batch);
            for (double& value : priorities) value = priority(rng);
            heap.update_priorities(ids.data(), priorities.data(), batch);
            for (int64_t j = 0; j < batch; ++j)
                if (std::count(ids.begin() + j + 1, ids.end(), ids[j]) == 0)  // last one wins
                    CHECK(heap.priority(ids[j]) == priorities[j]);
        }
        if (step % 500 == 499) {
            heap.sort();
            for (int64_t slot = 1; slot < heap.size(); ++slot)
                CHECK(rank_heap::comes_before(heap.entries()[slot - 1], heap.entries()[slot]));
        }
        check_invariants(heap);
    }
}

static void test_boundaries_by_hand() {
    // alpha = 1, N = 4, k = 2: S = 1, 1.5, 1.833, 2.083; the cut 2.083 / 2 = 1.042 lies in
    // rank 2 (1 < 1.042 <= 1.5), so the boundaries are [1, 2, 4].
    RankHeap heap(10, 1.0, 2, 0);
    for (int64_t id = 0; id < 4; ++id) heap.add(id);
    const std::vector<int64_t> expected{1, 2, 4};
    CHECK(heap.segment_boundaries() == expected);
    heap.add(4);  // N = 5: S(5) = 2.283, cut 1.142 still in rank 2
    const std::vector<int64_t> grown{1, 2, 5};
    CHECK(heap.segment_boundaries() == grown);
}

// find_ranks (the lock-step fast path) must give exactly find_rank_reference's rank (the
// obvious std::lower_bound) for masses anywhere in each segment, on the prefix sums S(r) of its
// ranks, one ulp either side of them, and just outside the segment.
static void test_fast_rank_lookup_equals_reference() {
    struct Case {
        int64_t capacity, batch;
        double alpha;
    };
    const Case cases[] = {{1, 1, 0.7},  {33, 32, 0.7},  {64, 16, 0.0},
                          {50, 8, 1.0}, {1000, 32, 0.7}, {100000, 64, 0.5}};
    std::mt19937_64 rng(3);
    std::uniform_real_distribution<double> unit(0.0, 1.0);
    int64_t compared = 0;
    for (const Case& c : cases) {
        RankHeap heap(c.capacity, c.alpha, c.batch, 0);
        std::vector<double> sums{0.0};  // S(r), summed in the header's order
        for (int64_t r = 1; r <= c.capacity; ++r)
            sums.push_back(sums.back() + std::pow(static_cast<double>(r), -c.alpha));
        for (int64_t id = 0; id < c.capacity; ++id) {
            heap.add(id);
            const int64_t n = heap.size();
            if (n < c.batch || (n > 200 && n % 997 != 0 && n != c.capacity)) continue;
            const std::vector<int64_t> bounds = heap.segment_boundaries();
            const double total = sums[n];
            std::vector<double> u(c.batch);
            std::vector<int64_t> ranks(c.batch);
            for (int trial = 0; trial < 40; ++trial) {
                for (int64_t j = 0; j < c.batch; ++j) {
                    const int64_t first = bounds[j], last = bounds[j + 1];
                    const int64_t r = first + static_cast<int64_t>(rng() % (last - first + 1));
                    const double k = static_cast<double>(c.batch);
                    switch (trial % 5) {
                        case 0: u[j] = total * (static_cast<double>(j) + unit(rng)) / k; break;
                        case 1: u[j] = sums[r]; break;
                        case 2: u[j] = std::nextafter(sums[r], 0.0); break;
                        case 3: u[j] = std::nextafter(sums[r], HUGE_VAL); break;
                        default: u[j] = (trial % 2 ? sums[first - 1] : sums[last] * 1.01); break;
                    }
                }
                heap.find_ranks(u.data(), ranks.data());
                for (int64_t j = 0; j < c.batch; ++j, ++compared)
                    CHECK(ranks[j] == heap.find_rank_reference(u[j], bounds[j], bounds[j + 1]));
            }
        }
    }
    CHECK(compared > 100000);
}

static void test_bad_input() {
    check_throws<std::invalid_argument>([] { RankHeap(0, 0.7, 1, 0); });
    check_throws<std::invalid_argument>([] { RankHeap(10, 1.5, 2, 0); });
    check_throws<std::invalid_argument>([] { RankHeap(10, 0.7, 11, 0); });
    RankHeap heap(10, 0.7, 2, 0);
    check_throws<rank_heap::IdOutOfRange>([&] { heap.add(10); });
    heap.add(3);
    std::vector<int64_t> ids(2);
    std::vector<float> weights(2);
    check_throws<std::invalid_argument>(
        [&] { heap.sample(0.5, ids.data(), weights.data(), ids.data()); });
    const int64_t absent = 4;
    const double one = 1.0;
    check_throws<std::invalid_argument>([&] { heap.update_priorities(&absent, &one, 1); });
    const int64_t present = 3;
    for (const double bad : {std::nan(""), HUGE_VAL, -0.5})
        check_throws<std::invalid_argument>([&] { heap.update_priorities(&present, &bad, 1); });
    CHECK(heap.priority(3) == 1.0);  // the failed updates changed nothing
}

static void test_restore() {
    RankHeap heap(50, 0.7, 4, 7);
    for (int64_t id = 0; id < 50; ++id) heap.add(id);
    std::vector<int64_t> ids(4), ranks(4), ids_copy(4), ranks_copy(4);
    std::vector<float> weights(4), weights_copy(4);
    heap.sample(0.4, ids.data(), weights.data(), ranks.data());
    RankHeap copy = RankHeap::restore(50, 0.7, 4, heap.entries(), heap.rng_state());
    heap.sample(0.4, ids.data(), weights.data(), ranks.data());
    copy.sample(0.4, ids_copy.data(), weights_copy.data(), ranks_copy.data());
    CHECK(ids == ids_copy && ranks == ranks_copy && weights == weights_copy);
    std::vector<rank_heap::Entry> broken = heap.entries();
    std::swap(broken.front(), broken.back());
    broken.front().priority = -1.0;
    check_throws<std::invalid_argument>(
        [&] { RankHeap::restore(50, 0.7, 4, broken, heap.rng_state()); });
    check_throws<std::invalid_argument>(
        [&] { RankHeap::restore(50, 0.7, 4, heap.entries(), heap.rng_state() + " 7"); });
}

int main() {
    test_random_operations();
    test_boundaries_by_hand();
    test_fast_rank_lookup_equals_reference();
    test_bad_input();
    test_restore();
    if (failures == 0) std::printf("test_rank_heap: all checks passed\n");
    return failures == 0 ? 0 : 1;
}
