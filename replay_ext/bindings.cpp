// Python bindings of rank_heap.hpp: only argument conversion, locking, the GIL and the state
// dict (state_dict / from_state_dict, which pickling is built on) live here.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <memory>
#include <mutex>
#include <utility>

#include "rank_heap.hpp"

namespace py = pybind11;
using rank_heap::RankHeap;

namespace {

// Version of the state_dict layout; from_state_dict refuses any other.
constexpr int64_t kStateFormat = 1;

// The GIL is released while the heap works, so a mutex keeps two Python threads from
// touching the same heap at once. Every method takes it.
struct LockedHeap {
    explicit LockedHeap(RankHeap h) : heap(std::move(h)) {}
    RankHeap heap;
    std::mutex mutex;
};

// A quick, const heap method as a binding that runs it under the mutex (the GIL stays held).
template <typename Result, typename... Args>
auto locked(Result (RankHeap::*method)(Args...) const) {
    return [method](LockedHeap& self, Args... args) {
        std::lock_guard<std::mutex> lock(self.mutex);
        return (self.heap.*method)(args...);
    };
}

// The mutex and the GIL, in that order: a heavy heap call that lets other Python threads run.
template <typename Call>
void without_gil(LockedHeap& self, Call call) {
    py::gil_scoped_release release;
    std::lock_guard<std::mutex> lock(self.mutex);
    call(self.heap);
}

// A short repr of a value for an error message.
std::string describe(const py::handle& value) {
    std::string text = py::repr(value).cast<std::string>();
    if (text.size() > 60) text = text.substr(0, 57) + "...";
    return py::str(py::type::handle_of(value).attr("__name__")).cast<std::string>() + " " + text;
}

// A 1-D array whose dtype kind is one of `kinds` (numpy codes: 'i' signed, 'u' unsigned,
// 'f' float), copied to a vector so the GIL can be released while it is used. An empty array
// (e.g. a float64 []) is accepted whatever its dtype.
template <typename T>
std::vector<T> copy_1d(const py::handle& values, const std::string& name, const std::string& kinds,
                       const std::string& kinds_meaning) {
    const py::array array = py::array::ensure(values);
    if (!array) throw std::invalid_argument(name + " must be array-like, got " + describe(values));
    if (array.ndim() != 1)
        throw std::invalid_argument(name + " must be a 1-D array, got " +
                                    std::to_string(array.ndim()) + " dimensions");
    if (array.size() > 0 && kinds.find(array.dtype().kind()) == std::string::npos)
        throw std::invalid_argument(name + " must be " + kinds_meaning + ", got dtype " +
                                    py::str(array.dtype()).cast<std::string>());
    const auto converted = py::array_t<T, py::array::c_style | py::array::forcecast>::ensure(array);
    return std::vector<T>(converted.data(), converted.data() + converted.size());
}

// Priority of ids[i] becomes values[i], or |values[i]| with `magnitudes`: what
// update_priorities and the deprecated update end in. `name` is what error messages call them.
void set_priorities(LockedHeap& self, const py::handle& ids, const py::handle& values,
                    const std::string& name, bool magnitudes) {
    const std::vector<int64_t> id_copy = copy_1d<int64_t>(ids, "ids", "iu", "integers");
    std::vector<double> priorities = copy_1d<double>(values, name, "fiu", "real numbers");
    if (id_copy.size() != priorities.size())
        throw std::invalid_argument("ids and " + name + " must have the same length, got " +
                                    std::to_string(id_copy.size()) + " and " +
                                    std::to_string(priorities.size()));
    if (magnitudes)
        for (double& value : priorities) value = std::fabs(value);
    const std::string checked_name = magnitudes ? "|" + name + "|" : name;
    without_gil(self, [&](RankHeap& heap) {
        heap.update_priorities(id_copy.data(), priorities.data(),
                               static_cast<int64_t>(priorities.size()), checked_name);
    });
}

// Ids and priorities in heap-array order (slot 0 first), as numpy arrays. The caller holds
// the mutex; heap_ids, heap_priorities and state_dict all read the array through this copy.
std::pair<py::array_t<int64_t>, py::array_t<double>> entry_arrays(const RankHeap& heap) {
    const auto& entries = heap.entries();
    py::array_t<int64_t> ids(static_cast<py::ssize_t>(entries.size()));
    py::array_t<double> priorities(static_cast<py::ssize_t>(entries.size()));
    int64_t* id_out = ids.mutable_data();
    double* priority_out = priorities.mutable_data();
    for (size_t slot = 0; slot < entries.size(); ++slot) {
        id_out[slot] = entries[slot].id;
        priority_out[slot] = entries[slot].priority;
    }
    return {ids, priorities};
}

std::pair<py::array_t<int64_t>, py::array_t<double>> locked_entry_arrays(LockedHeap& self) {
    std::lock_guard<std::mutex> lock(self.mutex);
    return entry_arrays(self.heap);
}

py::dict state_dict(LockedHeap& self) {
    std::lock_guard<std::mutex> lock(self.mutex);
    const RankHeap& heap = self.heap;
    auto [ids, priorities] = entry_arrays(heap);
    py::dict state;
    state["format"] = kStateFormat;
    state["capacity"] = heap.capacity();
    state["alpha"] = heap.alpha();
    state["batch_size"] = heap.batch_size();
    state["ids"] = ids;
    state["priorities"] = priorities;
    state["rng_state"] = heap.rng_state();
    return state;
}

// state[key] as a Python scalar, after checking it is one value whose numpy dtype kind is one
// of `kinds`: a Python or numpy scalar, or the 0-d array np.load gives back for one.
py::object state_scalar(const py::dict& state, const char* key, const std::string& kinds,
                        const std::string& kinds_meaning) {
    const py::object value = state[key];
    const py::array array = py::array::ensure(value);
    if (!array || array.ndim() != 0 || kinds.find(array.dtype().kind()) == std::string::npos)
        throw std::invalid_argument(std::string("state['") + key + "'] must be " + kinds_meaning +
                                    ", got " + describe(value));
    return array.attr("item")();
}

std::unique_ptr<LockedHeap> from_state_dict(const py::handle& state_object) {
    if (!py::isinstance<py::dict>(state_object))
        throw std::invalid_argument("state must be a dict, got " + describe(state_object));
    const py::dict state = py::reinterpret_borrow<py::dict>(state_object);
    static const std::vector<std::string> keys{"format", "capacity", "alpha", "batch_size",
                                                "ids",    "priorities", "rng_state"};
    for (const std::string& key : keys)
        if (!state.contains(key))
            throw std::invalid_argument("state is missing the key '" + key + "'");
    for (const auto& item : state)
        if (!py::isinstance<py::str>(item.first) ||
            std::find(keys.begin(), keys.end(), item.first.cast<std::string>()) == keys.end())
            throw std::invalid_argument("state has an unknown key " +
                                        py::repr(item.first).cast<std::string>());
    const int64_t format = state_scalar(state, "format", "i", "an integer").cast<int64_t>();
    if (format != kStateFormat)
        throw std::invalid_argument("state['format'] = " + std::to_string(format) +
                                    ": this replay_ext reads format " +
                                    std::to_string(kStateFormat) + " only");
    const std::vector<int64_t> ids = copy_1d<int64_t>(state["ids"], "state['ids']", "iu",
                                                      "integers");
    const std::vector<double> priorities =
        copy_1d<double>(state["priorities"], "state['priorities']", "f", "floats");
    if (ids.size() != priorities.size())
        throw std::invalid_argument("state has " + std::to_string(ids.size()) + " ids but " +
                                    std::to_string(priorities.size()) + " priorities");
    std::vector<rank_heap::Entry> entries(ids.size());
    for (size_t slot = 0; slot < ids.size(); ++slot) entries[slot] = {priorities[slot], ids[slot]};
    return std::make_unique<LockedHeap>(RankHeap::restore(
        state_scalar(state, "capacity", "i", "an integer").cast<int64_t>(),
        state_scalar(state, "alpha", "if", "a real number").cast<double>(),
        state_scalar(state, "batch_size", "i", "an integer").cast<int64_t>(), entries,
        state_scalar(state, "rng_state", "U", "a str").cast<std::string>()));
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

    static py::handle sample_type =
        py::module_::import("collections")
            .attr("namedtuple")("Sample", py::make_tuple("ids", "weights", "ranks"),
                                py::arg("module") = "replay_ext")
            .release();
    sample_type.attr("__doc__") =
        "One batch of RankBasedHeap.sample: ids (int64), importance weights (float32, the "
        "largest is 1) and 1-based ranks (int64), one per segment, in segment order.";
    m.attr("Sample") = sample_type;

    static py::handle pickling_error =
        py::object(py::module_::import("pickle").attr("PicklingError")).release();

    py::class_<LockedHeap>(m, "RankBasedHeap",
                           "Rank-based prioritized replay over ids [0, capacity): a binary "
                           "max-heap of (priority = |TD error|, id); slot s stands in for rank "
                           "s + 1.")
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
            "update_priorities",
            [](LockedHeap& self, const py::object& ids, const py::object& priorities) {
                set_priorities(self, ids, priorities, "priorities", false);
            },
            py::arg("ids"), py::arg("priorities"),
            "Set the priority of each id (|TD error|: finite, >= 0); all checked before anything "
            "changes, a repeated id takes its last value.")
        .def(
            "update",
            [](LockedHeap& self, const py::object& ids, const py::object& td_errors) {
                if (PyErr_WarnEx(PyExc_DeprecationWarning,
                                 "RankBasedHeap.update(ids, td_errors) is deprecated: use "
                                 "update_priorities(ids, np.abs(td_errors))",
                                 1) < 0)
                    throw py::error_already_set();
                set_priorities(self, ids, td_errors, "td_errors", true);
            },
            py::arg("ids"), py::arg("td_errors"),
            "Deprecated alias of update_priorities(ids, np.abs(td_errors)), kept for old scripts.")
        .def(
            "sample",
            [](LockedHeap& self, double beta) {
                const py::ssize_t k = self.heap.batch_size();
                py::array_t<int64_t> ids(k), ranks(k);
                py::array_t<float> weights(k);
                int64_t* id_out = ids.mutable_data();
                float* weight_out = weights.mutable_data();
                int64_t* rank_out = ranks.mutable_data();
                without_gil(self, [&](RankHeap& heap) {
                    heap.sample(beta, id_out, weight_out, rank_out);
                });
                return sample_type(ids, weights, ranks);
            },
            py::arg("beta"),
            "Draw one id per segment: Sample(ids int64, weights float32, ranks int64 1-based). "
            "beta in [0, 1] is the importance-sampling exponent.")
        .def(
            "sort",
            [](LockedHeap& self) { without_gil(self, [](RankHeap& heap) { heap.sort(); }); },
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
        .def("__len__", locked(&RankHeap::size))
        .def_property_readonly("max_priority", locked(&RankHeap::max_priority),
                               "The priority add() gives: the current maximum, 1.0 when empty.")
        .def_property_readonly("capacity", locked(&RankHeap::capacity))
        .def_property_readonly("alpha", locked(&RankHeap::alpha))
        .def_property_readonly("batch_size", locked(&RankHeap::batch_size))
        .def("heap_ids", [](LockedHeap& self) { return locked_entry_arrays(self).first; },
             "Ids in heap-array order (slot 0 first).")
        .def("heap_priorities", [](LockedHeap& self) { return locked_entry_arrays(self).second; },
             "Priorities in heap-array order (slot 0 first).")
        .def("position", locked(&RankHeap::position), py::arg("id"),
             "Heap slot of id, or -1 when it is not in the heap.")
        .def("priority", locked(&RankHeap::priority), py::arg("id"),
             "Priority (|TD error|) of id.")
        .def("state_dict", &state_dict,
             "The whole heap as plain values (numpy arrays, ints, floats, a str): format, "
             "capacity, alpha, batch_size, ids and priorities in heap-array order, rng_state.")
        .def_static("from_state_dict", &from_state_dict, py::arg("state"),
                    "The heap a state_dict describes, after checking every entry (ValueError "
                    "naming what is wrong); it samples exactly as the original would.")
        .def(
            "__reduce_ex__",
            [](LockedHeap& self, int protocol) {
                // Built on state_dict. Protocols 0 and 1 would go through copyreg, which cannot
                // build a pybind11 object (the interpreter aborts), so they are refused.
                if (protocol < 2) {
                    PyErr_SetString(pickling_error.ptr(),
                                    ("RankBasedHeap cannot be pickled with protocol " +
                                     std::to_string(protocol) + ": use protocol 2 or higher")
                                        .c_str());
                    throw py::error_already_set();
                }
                return py::make_tuple(py::module_::import("replay_ext._rank_heap")
                                          .attr("_heap_from_state_dict"),
                                      py::make_tuple(state_dict(self)));
            },
            py::arg("protocol"));

    // What a pickle calls to rebuild a heap: pybind11 cannot pickle a static method, it can this.
    m.def("_heap_from_state_dict", &from_state_dict, py::arg("state"));
}
