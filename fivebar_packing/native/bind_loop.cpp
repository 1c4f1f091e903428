// Python face of the loop thread, the SocketCAN bus and the bench's floor loop.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <stdexcept>

#include "loop.hpp"
#include "socketcan.hpp"

namespace py = pybind11;
using namespace fivebar;

void bind_loop(py::module_& m) {
  py::class_<SocketCanBus, Bus>(m, "SocketCanBus", "A SocketCAN raw socket on an interface such as can0.")
      .def(py::init<const std::string&>(), py::arg("channel"))
      .def(
          "open",
          [](SocketCanBus& bus) {
            try {
              bus.open();
            } catch (const std::runtime_error& e) {
              throw py::value_error(e.what());
            }
          },
          "Open and bind the raw socket (ValueError naming the interface and the reason).")
      .def("close", &SocketCanBus::close);

  py::class_<Loop>(m, "Loop", "The thread that steps the core once a period on absolute deadlines.")
      .def(py::init<Core&, double, int>(), py::arg("core"), py::arg("period_s"), py::arg("priority") = 20,
           py::keep_alive<1, 2>())
      .def("start", &Loop::start, py::call_guard<py::gil_scoped_release>())
      .def("stop", &Loop::stop, py::call_guard<py::gil_scoped_release>())
      .def_property_readonly("running", &Loop::running)
      .def_property_readonly("realtime", &Loop::realtime);

  m.def("monotonic_ns", &monotonic_ns, "CLOCK_MONOTONIC in ns (the core's time base).");
  m.def(
      "measure_floor",
      [](double period_s, double seconds, int priority) {
        std::vector<int64_t> late;
        {
          py::gil_scoped_release release;
          late = measure_floor(period_s, seconds, priority);
        }
        py::array_t<int64_t> out(static_cast<py::ssize_t>(late.size()));
        std::copy(late.begin(), late.end(), out.mutable_data());
        return out;
      },
      py::arg("period_s"), py::arg("seconds"), py::arg("priority") = 20,
      "A bare loop on the same deadlines and priority as the core's: each period's lateness, ns.");
}
