// fivebar_packing._motor_core: the Python face of the motor-rate core, and its testing submodule.
#include <pybind11/pybind11.h>

namespace py = pybind11;

void bind_core(py::module_& m);     // bind_core.cpp
void bind_sim(py::module_& m);      // bind_sim.cpp
void bind_loop(py::module_& m);     // bind_loop.cpp
void bind_testing(py::module_& t);  // bind_testing.cpp
void bind_stream(py::module_& m);   // bind_stream.cpp
void bind_stream_testing(py::module_& t);
void bind_feedback(py::module_& m);  // bind_feedback.cpp
void bind_feedback_testing(py::module_& t);

PYBIND11_MODULE(_motor_core, m) {
  m.doc() = "The CAN cycle of the packing cell: CiA 402 master core, loop thread, SocketCAN and simulated buses; the setpoint stream's publisher and the bridge's feedback path.";
  bind_core(m);
  bind_sim(m);
  bind_loop(m);
  bind_stream(m);
  bind_feedback(m);
  py::module_ t = m.def_submodule("testing", "Test and bench helpers of the motor core (not the product's face).");
  bind_testing(t);
  bind_stream_testing(t);
  bind_feedback_testing(t);
  // `from fivebar_packing._motor_core.testing import ScriptedBus`: the import system looks here first.
  py::module_::import("sys").attr("modules")[t.attr("__name__")] = t;
}
