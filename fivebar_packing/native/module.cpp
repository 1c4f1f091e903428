// fivebar_packing._motor_core: the Python face of the motor-rate core.
#include <pybind11/pybind11.h>

namespace py = pybind11;

void bind_core(py::module_& m);  // bind_core.cpp
void bind_sim(py::module_& m);   // bind_sim.cpp
void bind_loop(py::module_& m);  // bind_loop.cpp

PYBIND11_MODULE(_motor_core, m) {
  m.doc() = "The CAN cycle of the packing cell: CiA 402 master core, loop thread, SocketCAN and simulated buses.";
  bind_core(m);
  bind_sim(m);
  bind_loop(m);
}
