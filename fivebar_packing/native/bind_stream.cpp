// Python face of trajectory_node's native setpoint stream (stream.hpp), and of its queue for
// stepped tests (testing.StreamQueue).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <stdexcept>
#include <string>
#include <vector>

#include "stream.hpp"

namespace py = pybind11;
using namespace fivebar;

namespace {

using Deadlines = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;
using Rows = py::array_t<uint8_t, py::array::c_style | py::array::forcecast>;

struct Submission {
  std::vector<int64_t> deadlines;
  Rows rows;
  size_t row_size = 0;
  std::vector<StreamExtra> extras;
};

// ValueError names a shape that does not fit; rows (k, size) uint8, one per deadline.
Submission submission(const Deadlines& deadlines, const Rows& rows, const py::list& extras) {
  if (deadlines.ndim() != 1) throw py::value_error("deadline_ns must be one-dimensional");
  if (rows.ndim() != 2 || rows.shape(0) != deadlines.shape(0))
    throw py::value_error("rows must be (k, message size) uint8, one row per deadline");
  Submission s;
  s.deadlines.assign(deadlines.data(), deadlines.data() + deadlines.shape(0));
  s.rows = rows;
  s.row_size = static_cast<size_t>(rows.shape(1));
  for (const py::handle& h : extras) {
    const auto t = h.cast<py::tuple>();
    if (t.size() != 3) throw py::value_error("an extra is (row, publisher, bytes)");
    const std::string data = t[2].cast<py::bytes>();
    s.extras.push_back({t[0].cast<int>(), t[1].cast<int>(), std::vector<uint8_t>(data.begin(), data.end())});
  }
  return s;
}

void check(const std::string& why) {
  if (!why.empty()) throw py::value_error(why);
}

py::list outs(const std::vector<StreamQueue::Out>& v) {
  py::list l;
  for (const StreamQueue::Out& o : v)
    l.append(py::make_tuple(o.publisher, py::bytes(reinterpret_cast<const char*>(o.data.data()), o.data.size())));
  return l;
}

}  // namespace

void bind_stream(py::module_& m) {
  py::class_<SetpointStream>(m, "SetpointStream",
                             "Serialised messages published each at its deadline by a native thread (rcl).")
      .def(py::init([](std::vector<uintptr_t> publishers, int priority) {
             try {
               return new SetpointStream(std::move(publishers), priority);
             } catch (const std::invalid_argument& e) {
               throw py::value_error(e.what());
             }
           }),
           py::arg("publishers"), py::arg("priority") = 10,
           "publishers: rclpy Publisher.handle.pointer of each topic (0: the rows'), alive until stop()")
      .def(
          "submit",
          [](SetpointStream& st, const Deadlines& deadline_ns, const Rows& rows, const py::list& extras) {
            Submission s = submission(deadline_ns, rows, extras);
            std::string why;
            {
              py::gil_scoped_release release;
              why = st.submit(s.deadlines, s.rows.data(), s.row_size, std::move(s.extras));
            }
            check(why);
          },
          py::arg("deadline_ns"), py::arg("rows"), py::arg("extras"),
          "rows (k, size) to publish at deadline_ns (CLOCK_MONOTONIC, rising after every queued one); extras "
          "[(row, publisher, bytes)] after their row. ValueError names what does not fit (nothing queued).")
      .def("start", &SetpointStream::start, py::call_guard<py::gil_scoped_release>())
      .def("stop", &SetpointStream::stop, py::call_guard<py::gil_scoped_release>())
      .def_property_readonly("queued_until_ns", &SetpointStream::queued_until,
                             "the newest deadline queued (0: none yet)")
      .def_property_readonly("realtime", &SetpointStream::realtime)
      .def_property_readonly("running", &SetpointStream::running)
      .def(
          "counters",
          [](const SetpointStream& st) {
            const StreamCounters c = st.counters();
            py::dict d;
            d["published"] = c.published;
            d["skipped"] = c.skipped;
            d["extras"] = c.extras;
            d["failed"] = c.failed;
            d["last_error"] = c.last_error;
            d["starved"] = c.starved;
            return d;
          },
          "rows published and skipped, extras published, publish failures (and rcl's last code), starved wakes");
}

void bind_stream_testing(py::module_& t) {
  py::class_<StreamQueue>(t, "StreamQueue", "The setpoint stream's queue and its rule, without a thread.")
      .def(py::init<>())
      .def(
          "submit",
          [](StreamQueue& q, const Deadlines& deadline_ns, const Rows& rows, const py::list& extras) {
            Submission s = submission(deadline_ns, rows, extras);
            check(q.submit(s.deadlines, s.rows.data(), s.row_size, std::move(s.extras)));
          },
          py::arg("deadline_ns"), py::arg("rows"), py::arg("extras"))
      .def(
          "take_due",
          [](StreamQueue& q, int64_t now_ns) {
            std::vector<StreamQueue::Out> out;
            const int skipped = q.take_due(now_ns, out);
            return py::make_tuple(outs(out), skipped);
          },
          py::arg("now_ns"), "([(publisher, bytes)] in publishing order, rows skipped) due at now_ns")
      .def_property_readonly("next_deadline_ns", [](const StreamQueue& q) -> py::object {
        const int64_t d = q.next_deadline();
        return d == INT64_MAX ? py::object(py::none()) : py::object(py::int_(d));
      })
      .def_property_readonly("queued_until_ns", &StreamQueue::queued_until)
      .def_property_readonly("queued", &StreamQueue::queued);
}
