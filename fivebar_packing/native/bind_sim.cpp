// Python face of the simulated drives: SimBus (a Bus) and SimDrive.
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <cstring>
#include <string>
#include <vector>

#include "sim.hpp"

namespace py = pybind11;
using fivebar::Frame;
using fivebar::OdEntry;
using fivebar::SimBus;
using fivebar::SimDrive;
using fivebar::SimDriveConfig;
using fivebar::SimLoadConfig;

namespace {

int64_t as_int(const py::handle& h, int64_t fallback) {
  if (h.is_none()) return fallback;
  if (py::isinstance<py::bool_>(h)) return h.cast<bool>() ? 1 : 0;
  return h.cast<int64_t>();
}

// A drive dict: node_id, lag_s, initial_counts, od (sim_od.od_entries: (index, subindex, size,
// is_signed, readable, writable, default) tuples; default None reads as 0).
SimDriveConfig parse_drive(const py::dict& d) {
  SimDriveConfig c;
  if (!d.contains("node_id")) throw py::key_error("a simulated drive needs 'node_id'");
  c.node_id = d["node_id"].cast<int>();
  if (c.node_id < 1 || c.node_id > 127) throw py::value_error("node_id " + std::to_string(c.node_id) + " is not in 1..127");
  if (d.contains("lag_s")) c.lag_s = d["lag_s"].cast<double>();
  if (d.contains("initial_counts")) c.initial_counts = as_int(d["initial_counts"], 0);
  if (d.contains("od")) {
    for (const py::handle& item : d["od"]) {
      const py::tuple t = py::reinterpret_borrow<py::object>(item).cast<py::tuple>();
      if (t.size() != 7) throw py::value_error("an od entry is (index, subindex, size, is_signed, readable, writable, default)");
      OdEntry e;
      e.index = static_cast<uint16_t>(t[0].cast<int>());
      e.subindex = static_cast<uint8_t>(t[1].cast<int>());
      e.size = static_cast<uint8_t>(t[2].cast<int>());
      e.is_signed = t[3].cast<bool>();
      e.readable = t[4].cast<bool>();
      e.writable = t[5].cast<bool>();
      const py::handle v = t[6];
      if (v.is_none()) {
        e.value = 0;
      } else {
        // Unsigned 64-bit defaults beyond INT64_MAX keep their bits.
        const py::int_ i = py::reinterpret_borrow<py::object>(v).cast<py::int_>();
        e.value = static_cast<int64_t>(PyLong_AsUnsignedLongLongMask(i.ptr()));
      }
      c.od.push_back(e);
    }
  }
  return c;
}

// The load model (drives/sim_load.py sim_load_doc): node_ids, counts_per_rad, zero_offset (two
// each, crank AB then FE), n, values (11 n n), curve_rad_s, curve_nm.
SimLoadConfig parse_load(const py::dict& d) {
  SimLoadConfig c;
  for (const char* k : {"node_ids", "counts_per_rad", "zero_offset", "n", "values", "curve_rad_s", "curve_nm"})
    if (!d.contains(k)) throw py::key_error(std::string("a load model needs '") + k + "'");
  const auto ids = d["node_ids"].cast<std::vector<int>>();
  const auto cpr = d["counts_per_rad"].cast<std::vector<double>>();
  const auto zero = d["zero_offset"].cast<std::vector<int64_t>>();
  if (ids.size() != 2 || cpr.size() != 2 || zero.size() != 2)
    throw py::value_error("a load model's node_ids, counts_per_rad and zero_offset have two entries each");
  for (int k = 0; k < 2; ++k) {
    c.node_id[k] = ids[static_cast<size_t>(k)];
    c.counts_per_rad[k] = cpr[static_cast<size_t>(k)];
    c.zero_offset[k] = zero[static_cast<size_t>(k)];
  }
  c.n = d["n"].cast<int>();
  if (c.n < 2) throw py::value_error("a load model's n must be 2 or more, got " + std::to_string(c.n));
  c.values = d["values"].cast<std::vector<double>>();
  c.curve_speed = d["curve_rad_s"].cast<std::vector<double>>();
  c.curve_torque = d["curve_nm"].cast<std::vector<double>>();
  return c;
}

template <class Cls>
void def_bus(Cls& cls) {
  cls.def(py::init([](const py::list& drives, const py::object& load) {
            std::vector<SimDriveConfig> cfgs;
            for (const py::handle& h : drives) cfgs.push_back(parse_drive(h.cast<py::dict>()));
            const SimLoadConfig lc = load.is_none() ? SimLoadConfig{} : parse_load(load.cast<py::dict>());
            try {
              return new SimBus(cfgs, lc);
            } catch (const std::invalid_argument& exc) {
              throw py::value_error(exc.what());
            }
          }),
          py::arg("drives"), py::arg("load") = py::none(),
          "drives: a dict per drive; load: the two cranks' load model (drives/sim_load.py), None: none")
      .def("advance", &SimBus::advance, py::arg("t_ns"), py::call_guard<py::gil_scoped_release>(),
           "Heartbeats, heartbeat consumers and delayed TPDOs up to t_ns; frames from now on are stamped t_ns.")
      .def(
          "send",
          [](SimBus& bus, uint32_t id, const py::bytes& data, uint8_t flags) {
            const std::string s = data;
            if (s.size() > 8) throw py::value_error("a CAN frame carries at most 8 bytes");
            Frame f;
            f.id = id;
            f.flags = flags;
            f.len = static_cast<uint8_t>(s.size());
            std::memcpy(f.data, s.data(), s.size());
            py::gil_scoped_release release;
            return bus.send(f);
          },
          py::arg("id"), py::arg("data"), py::arg("flags") = 0,
          "Deliver a frame to every drive; False when it failed (error() says why).")
      .def(
          "recv",
          [](SimBus& bus) -> py::object {
            Frame f;
            bool ok;
            {
              py::gil_scoped_release release;
              ok = bus.recv(f);
            }
            if (!ok) return py::none();
            return py::make_tuple(f.t_ns, f.id, f.flags, py::bytes(reinterpret_cast<const char*>(f.data), f.len));
          },
          "The next frame the drives sent: (t_ns, id, flags, data), or None.")
      .def("error", [](const SimBus& bus) { return std::string(bus.error()); })
      .def("inject_error_frame", &SimBus::inject_error_frame, "An error frame (controller problem) appears on the bus.")
      .def("fail_sends", &SimBus::fail_sends, py::arg("n"), py::arg("why") = std::string("simulated send failure"),
           "The next n sends fail with `why`.")
      .def(
          "drive",
          [](SimBus& bus, int node_id) -> SimDrive& {
            const int i = bus.drive_index(node_id);
            if (i < 0) throw py::key_error("no simulated drive with node id " + std::to_string(node_id));
            return bus.drive(i);
          },
          py::arg("node_id"), py::return_value_policy::reference_internal)
      .def_property_readonly("node_ids", [](const SimBus& bus) {
        std::vector<int> ids;
        for (int i = 0; i < bus.n_drives(); ++i) ids.push_back(const_cast<SimBus&>(bus).drive(i).node_id());
        return ids;
      })
      .def("__len__", &SimBus::n_drives);
}

}  // namespace

void bind_sim(py::module_& m) {
  py::class_<SimDrive>(m, "SimDrive", "One simulated CiA 402 drive (owned by its SimBus).")
      .def("set_fault", &SimDrive::set_fault, py::arg("on"), py::arg("emcy") = true,
           "Raise (EMCY 0x1000 and the fault bit; emcy=False the bit alone) or clear a drive fault.")
      .def("drop_heartbeat", &SimDrive::drop_heartbeat, py::arg("on"))
      .def("set_lag", &SimDrive::set_lag, py::arg("seconds"))
      .def("delay_tpdo", &SimDrive::delay_tpdo, py::arg("seconds"))
      .def("silence_tpdo", &SimDrive::silence_tpdo, py::arg("on"))
      .def("silence_sdo", &SimDrive::silence_sdo, py::arg("on"))
      .def_property_readonly("node_id", &SimDrive::node_id)
      .def_property_readonly("position_counts", &SimDrive::position_counts)
      .def_property_readonly("velocity_counts", &SimDrive::velocity_counts)
      .def_property_readonly("statusword", &SimDrive::statusword)
      .def_property_readonly("nmt_state", &SimDrive::nmt_state)
      .def_property_readonly("syncs", &SimDrive::syncs)
      .def_property_readonly("torque_limited_syncs", &SimDrive::torque_limited_syncs,
                             "SYNCs at which the load model held this drive's torque at the peak curve")
      .def_property_readonly("peak_torque_use", &SimDrive::peak_torque_use,
                             "the largest |torque| / peak curve its lag asked for while following (load model)");

  // SimBus is a Bus (registered by bind_core, which module.cpp calls first): the core runs on it.
  py::class_<SimBus, fivebar::Bus> cls(m, "SimBus",
                                      "Simulated drives on an in-process bus: every sent frame reaches each drive at once.");
  def_bus(cls);
}
