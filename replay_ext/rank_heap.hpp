// Rank-based prioritized experience replay (Schaul et al. 2016, appendix B2), pure C++17.
//
// Transitions are ids in [0, capacity) (slots of the trainer's ring buffer). A binary max-heap
// over (priority = |TD error|, id), kept as an array, stands in for the sorted order: array slot
// s plays rank s + 1. A position map id -> slot makes updating any id O(log N).
//
// Heap order (a strict total order, so every state has one well-defined sorted form):
//   a comes before b  <=>  a.priority > b.priority, or equal priorities and a.id < b.id.
//
// Sampling: P(rank r) = r^-alpha / S(N) with S(n) = sum_{i<=n} i^-alpha (cached for the whole
// capacity). The mass [0, S(N)) is cut into batch_size equal segments; segment j draws
// u ~ U[j/k, (j+1)/k) * S(N) and takes the rank r with S(r-1) < u <= S(r). The union of the
// segments is the whole mass, so the marginal over ranks is exactly P. find_ranks() is a
// branch-free fast path of that lookup; find_rank_reference() is the obvious std::lower_bound.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <random>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace rank_heap {

// An id outside [0, capacity). Python sees IdOutOfRangeError (an IndexError and a ValueError).
struct IdOutOfRange : std::out_of_range {
    using std::out_of_range::out_of_range;
};

struct Entry {
    double priority;
    int64_t id;
};

inline bool comes_before(const Entry& a, const Entry& b) {
    return a.priority > b.priority || (a.priority == b.priority && a.id < b.id);
}

template <typename T>
std::string str(const T& value) {
    std::ostringstream out;
    out << value;
    return out.str();
}

class RankHeap {
public:
    RankHeap(int64_t capacity, double alpha, int64_t batch_size, int64_t seed)
        : capacity_(capacity), alpha_(alpha), batch_size_(batch_size) {
        if (capacity <= 0)
            throw std::invalid_argument("capacity must be > 0, got " + str(capacity));
        if (batch_size <= 0)
            throw std::invalid_argument("batch_size must be > 0, got " + str(batch_size));
        if (batch_size > capacity)
            throw std::invalid_argument("batch_size must be <= capacity, got batch_size " +
                                        str(batch_size) + " > capacity " + str(capacity));
        if (!(alpha >= 0.0 && alpha <= 1.0))
            throw std::invalid_argument("alpha must be in [0, 1], got " + str(alpha));
        if (seed < 0) throw std::invalid_argument("seed must be >= 0, got " + str(seed));
        rng_.seed(static_cast<uint64_t>(seed));
        position_.assign(static_cast<size_t>(capacity), -1);
        heap_.reserve(static_cast<size_t>(capacity));
        prefix_mass_.resize(static_cast<size_t>(capacity) + 1);
        prefix_mass_[0] = 0.0;
        for (int64_t r = 1; r <= capacity; ++r)
            prefix_mass_[r] = prefix_mass_[r - 1] + std::pow(static_cast<double>(r), -alpha);
        boundaries_.resize(static_cast<size_t>(batch_size) + 1);
        search_u_.resize(static_cast<size_t>(batch_size));
        search_first_.resize(static_cast<size_t>(batch_size));
        search_length_.resize(static_cast<size_t>(batch_size));
    }

    int64_t size() const { return static_cast<int64_t>(heap_.size()); }
    int64_t capacity() const { return capacity_; }
    double alpha() const { return alpha_; }
    int64_t batch_size() const { return batch_size_; }

    // The priority new transitions get: the current maximum (the root), 1.0 when empty.
    double max_priority() const { return heap_.empty() ? 1.0 : heap_[0].priority; }

    // New id, or an id already present (ring-buffer overwrite): it gets the max priority.
    void add(int64_t id) {
        check_in_range(id, "id");
        const double priority = max_priority();
        int64_t slot = position_[id];
        if (slot < 0) {
            slot = size();
            heap_.push_back({priority, id});
            position_[id] = slot;
        }
        heap_[slot].priority = priority;
        sift_up(slot);
    }

    // Priority of ids[i] becomes priorities[i] (= |TD error|, finite, >= 0). All inputs are
    // checked before anything changes; a repeated id takes its last value. `name` is what error
    // messages call the priorities.
    void update_priorities(const int64_t* ids, const double* priorities, int64_t n,
                           const std::string& name = "priorities") {
        for (int64_t i = 0; i < n; ++i) {
            if (ids[i] < 0 || ids[i] >= capacity_)
                throw_out_of_range("ids[" + str(i) + "]", ids[i]);
            if (position_[ids[i]] < 0)
                throw std::invalid_argument("ids[" + str(i) + "] = " + str(ids[i]) +
                                            " is not in the heap");
            if (!(std::isfinite(priorities[i]) && priorities[i] >= 0.0))
                throw std::invalid_argument(name + "[" + str(i) + "] = " + str(priorities[i]) +
                                            " (id " + str(ids[i]) +
                                            ") is not a finite value >= 0");
        }
        for (int64_t i = 0; i < n; ++i) set_priority(position_[ids[i]], priorities[i]);
    }

    // One draw per segment, in segment order. Writes batch_size ids, weights and 1-based ranks.
    // Weight = (N P(i))^-beta / max over the batch = (rank / max rank in batch)^(alpha beta).
    void sample(double beta, int64_t* ids, float* weights, int64_t* ranks) {
        if (!(beta >= 0.0 && beta <= 1.0))
            throw std::invalid_argument("beta must be in [0, 1], got " + str(beta));
        if (heap_.empty()) throw std::invalid_argument("cannot sample from an empty heap");
        if (size() < batch_size_)
            throw std::invalid_argument("cannot sample a batch of " + str(batch_size_) +
                                        " from a heap of only " + str(size()) + " transitions");
        const double total = prefix_mass_[size()];
        const double k = static_cast<double>(batch_size_);
        // Same rounding as the cuts in segment_boundaries(), so u never leaves segment j's rank
        // range (find_rank_reference's clamp only catches the top cut, which is N by definition).
        for (int64_t j = 0; j < batch_size_; ++j)
            search_u_[j] = total * (static_cast<double>(j) + uniform01()) / k;
        find_ranks(search_u_.data(), ranks);
        int64_t max_rank = 1;
        for (int64_t j = 0; j < batch_size_; ++j) {
            ids[j] = heap_[ranks[j] - 1].id;
            max_rank = std::max(max_rank, ranks[j]);
        }
        const double exponent = alpha_ * beta;
        for (int64_t j = 0; j < batch_size_; ++j)
            weights[j] = static_cast<float>(
                std::pow(static_cast<double>(ranks[j]) / static_cast<double>(max_rank), exponent));
    }

    // The obvious rank lookup: the first rank r in [first, last] with S(r) >= u, i.e. the r with
    // S(r-1) < u <= S(r); last when rounding puts u above S(last). find_ranks is its fast path;
    // test_rank_heap.cpp checks that both give the same rank on many random and edge inputs.
    int64_t find_rank_reference(double u, int64_t first, int64_t last) const {
        const auto begin = prefix_mass_.begin();
        return std::min<int64_t>(std::lower_bound(begin + first, begin + last + 1, u) - begin, last);
    }

    // ranks[j] = find_rank_reference(u[j], bounds[j], bounds[j + 1]) for every segment j, with
    // bounds = segment_boundaries(). Fast path: instead of one std::lower_bound per segment (a
    // chain of dependent, mispredicted branches), the batch_size binary searches run in lock
    // step, branch-free. The searches are independent, so their memory reads overlap instead of
    // waiting for each other (S stops fitting in the cache at large capacities).
    void find_ranks(const double* u, int64_t* ranks) {
        const std::vector<int64_t>& bounds = segment_boundaries();
        // Per segment: search_first_ = the last r known to have S(r) < u (or the range start),
        // search_length_ = how many candidates from there on are left.
        int64_t longest = 1;
        for (int64_t j = 0; j < batch_size_; ++j) {
            search_first_[j] = bounds[j];
            search_length_[j] = bounds[j + 1] - bounds[j] + 1;
            longest = std::max(longest, search_length_[j]);
        }
        // A finished search (length 1) takes steps of 0 until the longest one is done.
        for (int64_t remaining = longest; remaining > 1; remaining -= remaining / 2) {
            for (int64_t j = 0; j < batch_size_; ++j) {
                const int64_t half = search_length_[j] / 2;
                const bool below = prefix_mass_[search_first_[j] + half] < u[j];
                search_first_[j] += half * below;  // arithmetic, not a branch
                search_length_[j] -= half;
            }
        }
        for (int64_t j = 0; j < batch_size_; ++j) {
            const int64_t first = search_first_[j];
            ranks[j] = std::min(first + (prefix_mass_[first] < u[j] ? 1 : 0), bounds[j + 1]);
        }
    }

    // bounds[j] = the rank holding the cut j/k of the mass (rule S(r-1) < cut <= S(r));
    // bounds[0] = 1, bounds[k] = N. Segment j draws ranks in [bounds[j], bounds[j+1]]: when a
    // cut falls inside a rank, both neighbouring segments can draw it. Cached for the current N,
    // so the plain std::lower_bound per cut needs no fast path.
    const std::vector<int64_t>& segment_boundaries() {
        if (heap_.empty()) throw std::invalid_argument("an empty heap has no segments");
        if (boundaries_size_ != size()) {
            const double total = prefix_mass_[size()];
            const double k = static_cast<double>(batch_size_);
            boundaries_[0] = 1;
            for (int64_t j = 1; j < batch_size_; ++j) {
                const double cut = total * static_cast<double>(j) / k;
                boundaries_[j] = std::lower_bound(prefix_mass_.begin() + 1,
                                                  prefix_mass_.begin() + size() + 1, cut) -
                                 prefix_mass_.begin();
            }
            boundaries_[batch_size_] = size();
            boundaries_size_ = size();
        }
        return boundaries_;
    }

    // A sorted array is a valid heap: afterwards slot order is the exact rank order.
    void sort() {
        // A lambda, not the function pointer, so std::sort inlines the comparison.
        std::sort(heap_.begin(), heap_.end(),
                  [](const Entry& a, const Entry& b) { return comes_before(a, b); });
        for (int64_t slot = 0; slot < size(); ++slot) position_[heap_[slot].id] = slot;
    }

    const std::vector<Entry>& entries() const { return heap_; }

    int64_t position(int64_t id) const {
        check_in_range(id, "id");
        return position_[id];
    }

    double priority(int64_t id) const {
        const int64_t slot = position(id);
        if (slot < 0) throw std::invalid_argument("id = " + str(id) + " is not in the heap");
        return heap_[slot].priority;
    }

    std::string rng_state() const { return str(rng_); }

    // Rebuilds a heap from entries() and rng_state(), checking that they describe a valid heap.
    static RankHeap restore(int64_t capacity, double alpha, int64_t batch_size,
                            const std::vector<Entry>& entries, const std::string& rng_state) {
        RankHeap heap(capacity, alpha, batch_size, 0);
        if (static_cast<int64_t>(entries.size()) > capacity)
            throw std::invalid_argument("state holds " + str(entries.size()) +
                                        " entries, more than capacity " + str(capacity));
        for (const Entry& entry : entries) {
            const std::string index = "[" + str(heap.size()) + "]";
            heap.check_in_range(entry.id, "state ids" + index);
            if (heap.position_[entry.id] >= 0)
                throw std::invalid_argument("state ids" + index + " = " + str(entry.id) +
                                            " repeats an earlier id");
            if (!(std::isfinite(entry.priority) && entry.priority >= 0.0))
                throw std::invalid_argument("state priorities" + index + " = " +
                                            str(entry.priority) + " is not a finite value >= 0");
            heap.position_[entry.id] = heap.size();
            heap.heap_.push_back(entry);
        }
        for (int64_t slot = 1; slot < heap.size(); ++slot)
            if (comes_before(heap.heap_[slot], heap.heap_[(slot - 1) / 2]))
                throw std::invalid_argument("state entries violate the heap order at slot " +
                                            str(slot));
        std::istringstream in(rng_state);
        in >> heap.rng_;
        if (in.fail() || !(in >> std::ws).eof())
            throw std::invalid_argument("state holds an unreadable RNG state");
        return heap;
    }

private:
    void check_in_range(int64_t id, const std::string& name) const {
        if (id < 0 || id >= capacity_) throw_out_of_range(name, id);
    }

    [[noreturn]] void throw_out_of_range(const std::string& name, int64_t id) const {
        throw IdOutOfRange(name + " = " + str(id) + " is out of range [0, " + str(capacity_) +
                           ")");
    }

    // 53 random bits -> [0, 1), the same on every platform (std distributions are not).
    double uniform01() { return static_cast<double>(rng_() >> 11) * 0x1.0p-53; }

    void place(int64_t slot, const Entry& entry) {
        heap_[slot] = entry;
        position_[entry.id] = slot;
    }

    void set_priority(int64_t slot, double priority) {
        const Entry old = heap_[slot];
        heap_[slot].priority = priority;
        if (comes_before(heap_[slot], old))
            sift_up(slot);
        else
            sift_down(slot);
    }

    // Both sifts carry the moving entry in a "hole" and write it once at the end.
    void sift_up(int64_t slot) {
        const Entry moving = heap_[slot];
        while (slot > 0) {
            const int64_t parent = (slot - 1) / 2;
            if (!comes_before(moving, heap_[parent])) break;
            place(slot, heap_[parent]);
            slot = parent;
        }
        place(slot, moving);
    }

    void sift_down(int64_t slot) {
        const Entry moving = heap_[slot];
        const int64_t n = size();
        while (true) {
            int64_t child = 2 * slot + 1;
            if (child >= n) break;
            if (child + 1 < n && comes_before(heap_[child + 1], heap_[child])) ++child;
            if (!comes_before(heap_[child], moving)) break;
            place(slot, heap_[child]);
            slot = child;
        }
        place(slot, moving);
    }

    int64_t capacity_;
    double alpha_;
    int64_t batch_size_;
    std::mt19937_64 rng_;
    std::vector<Entry> heap_;
    std::vector<int64_t> position_;      // id -> heap slot, -1 when absent
    std::vector<double> prefix_mass_;    // prefix_mass_[r] = S(r) = sum_{i<=r} i^-alpha
    std::vector<int64_t> boundaries_;    // valid while size() == boundaries_size_
    int64_t boundaries_size_ = -1;
    std::vector<double> search_u_;  // scratch of sample(): per segment the drawn mass u,
    std::vector<int64_t> search_first_, search_length_;  // and of find_ranks(): its search range
};

}  // namespace rank_heap
