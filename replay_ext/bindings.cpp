// Python bindings of rank_heap.hpp: only argument conversion, locking and the GIL live here.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <mutex>

#include "rank_heap.hpp"

namespace py = pybind11;
using rank_heap::RankHeap;

namespace {

// The GIL is released while the heap works, so a mutex keeps two Python threads from
// touching the same heap at once. Every method takes it.
struct LockedHeap {
    explicit LockedHeap(RankHeap h) : heap(std::move(h)) {}
    RankHeap heap;
    std::mutex mutex;
};

// A 1-D array whose dtype kind is one of `kinds` (numpy codes: 'i' signed, 'u' unsigned,
// 'f' float), copied to a vector so the GIL can be released while it is used. An empty array
// (e.g. a float64 []) is accepted whatever its dtype.
template <typename T>
std::vector<T> copy_1d(const py::object& values, const std::string& name, const std::string& kinds,
                       const std::string& kinds_meaning) {
    const py::array array = py::array::ensure(values);
    if (!array) throw std::invalid_argument(name + " must be array-like");
    if (array.ndim() != 1)
        throw std::invalid_argument(name + " must be a 1-D array, got " +
                                    std::to_string(array.ndim()) + " dimensions");
    if (array.size() > 0 && kinds.find(array.dtype().kind()) == std::string::npos)
        throw std::invalid_argument(name + " must be " + kinds_meaning + ", got dtype " +
                                    py::str(array.dtype()).cast<std::string>());
    const auto converted = py::array_t<T, py::array::c_style | py::array::forcecast>::ensure(array);
    return std::vector<T>(converted.data(), converted.data() + converted.size());
}

std::vector<int64_t> copy_ids(const py::object& values) {
    return copy_1d<int64_t>(values, "ids", "iu", "integers");
}

std::vector<double> copy_td_errors(const py::object& values) {
    return copy_1d<double>(values, "td_errors", "fiu", "real numbers");
}

py::tuple get_state(LockedHeap& self) {
    std::lock_guard<std::mutex> lock(self.mutex);
    const RankHeap& heap = self.heap;
    const auto& entries = heap.entries();
    py::array_t<int64_t> ids(static_cast<py::ssize_t>(entries.size()));
    py::array_t<double> priorities(static_cast<py::ssize_t>(entries.size()));
    int64_t* id_out = ids.mutable_data();
    double* priority_out = priorities.mutable_data();
    for (size_t slot = 0; slot < entries.size(); ++slot) {
        id_out[slot] = entries[slot].id;
        priority_out[slot] = entries[slot].priority;
    }
    return py::make_tuple(heap.capacity(), heap.alpha(), heap.batch_size(), ids, priorities,
                          py::bytes(heap.rng_state()));
}

LockedHeap* set_state(const py::tuple& state) {
    if (state.size() != 6)
        throw std::invalid_argument("pickled RankBasedHeap state must have 6 items, got " +
                                    std::to_string(state.size()));
    const std::vector<int64_t> ids = copy_ids(state[3]);
    const std::vector<double> priorities =
        copy_1d<double>(state[4], "state priorities", "f", "floats");
    if (ids.size() != priorities.size())
        throw std::invalid_argument("pickled state has " + std::to_string(ids.size()) +
                                    " ids but " + std::to_string(priorities.size()) +
                                    " priorities");
    std::vector<rank_heap::Entry> entries(ids.size());
    for (size_t slot = 0; slot < ids.size(); ++slot) entries[slot] = {priorities[slot], ids[slot]};
    return new LockedHeap(RankHeap::restore(state[0].cast<int64_t>(), state[1].cast<double>(),
                                            state[2].cast<int64_t>(), entries,
                                            state[5].cast<std::string>()));
}

}  // namespace

PYBIND11_MODULE(_rank_heap, m) {
    m.doc() = "Rank-based prioritized replay: a binary max-heap in C++ (see replay_ext).";

    // An id out of range is both an IndexError and a ValueError, so either except clause works.
    static py::handle id_error(PyErr_NewException(
        "replay_ext.IdOutOfRangeError", py::make_tuple(py::handle(PyExc_IndexError),
                                                       py::handle(PyExc_ValueError)).ptr(),
        nullptr));
    m.attr("IdOutOfRangeError") = id_error;
    py::register_exception_translator([](std::exception_ptr error) {
        try {
            if (error) std::rethrow_exception(error);
        } catch (const rank_heap::IdOutOfRange& e) {
            PyErr_SetString(id_error.ptr(), e.what());
        }
    });

    py::class_<LockedHeap>(m, "RankBasedHeap",
                           "Rank-based prioritized replay over ids [0, capacity): a binary "
                           "max-heap of (|TD error|, id); slot s stands in for rank s + 1.")
        .def(py::init([](int64_t capacity, double alpha, int64_t batch_size, int64_t seed) {
                 return new LockedHeap(RankHeap(capacity, alpha, batch_size, seed));
             }),
             py::arg("capacity"), py::arg("alpha") = 0.7, py::arg("batch_size") = 32,
             py::arg("seed") = 0)
        .def(
            "add",
            [](LockedHeap& self, int64_t id) {
                std::lock_guard<std::mutex> lock(self.mutex);
                self.heap.add(id);
            },
            py::arg("id"),
            "Insert id (or re-insert it on ring-buffer overwrite) with the current max priority.")
        .def(
            "update",
            [](LockedHeap& self, const py::object& ids, const py::object& td_errors) {
                const std::vector<int64_t> id_copy = copy_ids(ids);
                const std::vector<double> td_copy = copy_td_errors(td_errors);
                if (id_copy.size() != td_copy.size())
                    throw std::invalid_argument(
                        "ids and td_errors must have the same length, got " +
                        std::to_string(id_copy.size()) + " and " + std::to_string(td_copy.size()));
                py::gil_scoped_release release;
                std::lock_guard<std::mutex> lock(self.mutex);
                self.heap.update(id_copy.data(), td_copy.data(),
                                 static_cast<int64_t>(id_copy.size()));
            },
            py::arg("ids"), py::arg("td_errors"),
            "Set the priority of each id to |td error| (all checked before anything changes).")
        .def(
            "sample",
            [](LockedHeap& self, double beta, bool return_ranks) -> py::tuple {
                const py::ssize_t k = self.heap.batch_size();
                py::array_t<int64_t> ids(k);
                py::array_t<float> weights(k);
                std::vector<int64_t> ranks(static_cast<size_t>(k));
                int64_t* id_out = ids.mutable_data();
                float* weight_out = weights.mutable_data();
                {
                    py::gil_scoped_release release;
                    std::lock_guard<std::mutex> lock(self.mutex);
                    self.heap.sample(beta, id_out, weight_out, ranks.data());
                }
                if (!return_ranks) return py::make_tuple(ids, weights);
                return py::make_tuple(ids, weights, py::array_t<int64_t>(k, ranks.data()));
            },
            py::arg("beta"), py::arg("return_ranks") = false,
            "Draw one id per segment: (ids int64, weights float32[, ranks int64 1-based]).")
        .def(
            "sort",
            [](LockedHeap& self) {
                py::gil_scoped_release release;
                std::lock_guard<std::mutex> lock(self.mutex);
                self.heap.sort();
            },
            "Fully sort the array, so slot order is the exact rank order again.")
        .def(
            "segment_boundaries",
            [](LockedHeap& self) {
                std::lock_guard<std::mutex> lock(self.mutex);
                const std::vector<int64_t>& bounds = self.heap.segment_boundaries();
                return py::array_t<int64_t>(static_cast<py::ssize_t>(bounds.size()),
                                            bounds.data());
            },
            "int64 (batch_size + 1,): segment j draws ranks in [b[j], b[j + 1]] (1-based).")
        .def("__len__",
             [](LockedHeap& self) {
                 std::lock_guard<std::mutex> lock(self.mutex);
                 return self.heap.size();
             })
        .def_property_readonly("max_priority",
                               [](LockedHeap& self) {
                                   std::lock_guard<std::mutex> lock(self.mutex);
                                   return self.heap.max_priority();
                               })
        .def_property_readonly("capacity", [](LockedHeap& self) { return self.heap.capacity(); })
        .def_property_readonly("alpha", [](LockedHeap& self) { return self.heap.alpha(); })
        .def_property_readonly("batch_size",
                               [](LockedHeap& self) { return self.heap.batch_size(); })
        .def(
            "heap_ids",
            [](LockedHeap& self) {
                std::lock_guard<std::mutex> lock(self.mutex);
                const auto& entries = self.heap.entries();
                py::array_t<int64_t> ids(static_cast<py::ssize_t>(entries.size()));
                int64_t* out = ids.mutable_data();
                for (size_t slot = 0; slot < entries.size(); ++slot) out[slot] = entries[slot].id;
                return ids;
            },
            "Ids in heap-array order (slot 0 first).")
        .def(
            "heap_priorities",
            [](LockedHeap& self) {
                std::lock_guard<std::mutex> lock(self.mutex);
                const auto& entries = self.heap.entries();
                py::array_t<double> priorities(static_cast<py::ssize_t>(entries.size()));
                double* out = priorities.mutable_data();
                for (size_t slot = 0; slot < entries.size(); ++slot)
                    out[slot] = entries[slot].priority;
                return priorities;
            },
            "Priorities in heap-array order (slot 0 first).")
        .def(
            "position",
            [](LockedHeap& self, int64_t id) {
                std::lock_guard<std::mutex> lock(self.mutex);
                return self.heap.position(id);
            },
            py::arg("id"), "Heap slot of id, or -1 when it is not in the heap.")
        .def(
            "priority",
            [](LockedHeap& self, int64_t id) {
                std::lock_guard<std::mutex> lock(self.mutex);
                return self.heap.priority(id);
            },
            py::arg("id"), "Priority (|TD error|) of id.")
        .def(py::pickle(&get_state, &set_state));
}
