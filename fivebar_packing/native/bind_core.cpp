// Python face of the core (core.hpp): the enums, Config, Core, its Snapshot, and the window
// checks the Python side shares. Test helpers are in bind_testing.cpp.
#include <pybind11/native_enum.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <memory>
#include <optional>
#include <stdexcept>
#include <thread>
#include <vector>

#include "bind_common.hpp"
#include "cdr.hpp"
#include "core.hpp"

namespace py = pybind11;
using namespace fivebar;

Frame make_frame(uint32_t id, const py::bytes& data, int flags) {
  const std::string d = data;
  if (d.size() > 8) throw py::value_error("a classic CAN frame carries 0..8 data bytes, got " + std::to_string(d.size()));
  if (flags < 0 || flags > 0xFF) throw py::value_error("flags must fit in a byte");
  Frame f;
  f.id = id;
  f.len = static_cast<uint8_t>(d.size());
  f.flags = static_cast<uint8_t>(flags);
  std::memcpy(f.data, d.data(), d.size());
  return f;
}

py::tuple frame_tuple(const Frame& f) {
  return py::make_tuple(f.t_ns, f.id, f.flags, py::bytes(reinterpret_cast<const char*>(f.data), std::min<int>(f.len, 8)));
}

py::list frames_out(const std::vector<Frame>& v) {
  py::list out;
  for (const Frame& f : v) out.append(frame_tuple(f));
  return out;
}

namespace {

// OSError (FileNotFoundError, PermissionError, ...) of errno `e`, naming the file.
[[noreturn]] void raise_os_error(int e, const std::string& path) {
  errno = e;
  PyErr_SetFromErrnoWithFilename(PyExc_OSError, path.c_str());
  throw py::error_already_set();
}

using Arr = py::array_t<double, py::array::c_style | py::array::forcecast>;

// A window's fields as row-major arrays: t (n,), pos/vel/acc (n, 2).
struct WindowArrays {
  Arr t, pos, vel, acc;
  int n;
};

WindowArrays window_arrays(const py::object& t, const py::object& pos, const py::object& vel, const py::object& acc) {
  WindowArrays w{Arr::ensure(t), Arr::ensure(pos), Arr::ensure(vel), Arr::ensure(acc), 0};
  if (!w.t || !w.pos || !w.vel || !w.acc) throw py::value_error("window fields must be float arrays");
  if (w.t.ndim() != 1) throw py::value_error("t must have shape (n,)");
  const py::ssize_t n = w.t.shape(0);
  for (const Arr* a : {&w.pos, &w.vel, &w.acc})
    if (a->ndim() != 2 || a->shape(0) != n || a->shape(1) != N_AXES)
      throw py::value_error("pos, vel and acc must have shape (n, 2) with n = len(t) = " + std::to_string(n));
  w.n = static_cast<int>(n);
  return w;
}

// What Core.snapshot returns: the copy itself, read through attributes (nothing is converted until
// it is read), the axes made once on first read, the histograms only in a full snapshot.
struct PySnapshot {
  Snapshot s;
  py::object axes;
  py::object period_hist = py::none(), age_hist = py::none();
};

template <size_t N>
py::array_t<uint64_t> hist(const uint64_t (&h)[N]) {
  py::array_t<uint64_t> a(static_cast<py::ssize_t>(N));
  std::memcpy(a.mutable_data(), h, sizeof h);
  a.attr("setflags")(py::arg("write") = false);
  return a;
}

// Read-only attributes of a field of `s` (numbers as they are, texts as str).
template <class C, class S, class T>
void ro(py::class_<C>& cls, const char* name, T S::*field, S C::*part) {
  cls.def_property_readonly(name, [field, part](const C& c) { return (c.*part).*field; });
}
template <class C, class S, size_t N>
void ro(py::class_<C>& cls, const char* name, char (S::*field)[N], S C::*part) {
  cls.def_property_readonly(name, [field, part](const C& c) { return std::string((c.*part).*field); });
}

std::pair<double, double> pair_of(const py::tuple& t, const char* what) {
  if (t.size() != N_AXES) throw py::value_error(std::string(what) + " needs 2 values");
  return {t[0].cast<double>(), t[1].cast<double>()};
}

void bind_enums(py::module_& m) {
  py::native_enum<State>(m, "State", "enum.Enum", "The core's state.")
      .value("INIT", State::INIT, "not enabled yet")
      .value("READY", State::READY, "drives enabled, holding; waits for a stream that starts at the actual position")
      .value("FOLLOWING", State::FOLLOWING, "following the setpoint stream")
      .value("FAULT", State::FAULT, "both axes stopped (quick stop while moving, else holding) until RECOVER")
      .value("CLOSED", State::CLOSED, "shut down")
      .finalize();
  py::native_enum<Command>(m, "Command", "enum.Enum", "What Core.command asks of the loop.")
      .value("START_CYCLIC", Command::START_CYCLIC, "SYNC and RPDOs every period (after NMT start)")
      .value("ENABLE", Command::ENABLE, "walk both drives to Operation Enabled, then READY")
      .value("RECOVER", Command::RECOVER, "from FAULT: wait for heartbeat and TPDO, fault reset, walk, READY")
      .value("CLOSE", Command::CLOSE, "quick stop if moving, disable voltage, cyclic off, CLOSED")
      .value("RAISE_FAULT", Command::RAISE_FAULT, "a fault raised from outside (its text), acted on in the next period")
      .value("DISABLE", Command::DISABLE, "quick stop if moving, disable voltage, cyclic on, INIT (ENABLE may follow)")
      .finalize();
  py::native_enum<DriveState> ds(m, "DriveState", "enum.Enum", "A drive's CiA 402 state, decoded from its statusword.");
  for (const StateRow& r : STATE_TABLE) {
    static const char* const names[] = {"NOT_READY_TO_SWITCH_ON", "SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON",
                                        "SWITCHED_ON", "OPERATION_ENABLED", "QUICK_STOP_ACTIVE",
                                        "FAULT_REACTION_ACTIVE", "FAULT"};
    ds.value(names[static_cast<int>(r.state)], r.state, r.name);
  }
  ds.finalize();
}

void bind_snapshot(py::module_& m) {
  py::class_<AxisSnapshot> ax(m, "AxisSnapshot", "One axis in a Snapshot (read-only).");
  ax.def_readonly("statusword", &AxisSnapshot::statusword)
      .def_readonly("controlword", &AxisSnapshot::controlword)
      .def_property_readonly("cia402_state", [](const AxisSnapshot& x) { return decode_state(x.statusword); })
      .def_readonly("position_counts", &AxisSnapshot::position_counts)
      .def_readonly("velocity_counts", &AxisSnapshot::velocity_counts)
      .def_readonly("position", &AxisSnapshot::position, "rad, unwrapped")
      .def_readonly("velocity", &AxisSnapshot::velocity, "rad/s")
      .def_readonly("target", &AxisSnapshot::target, "rad, the last target sent")
      .def_readonly("following_error", &AxisSnapshot::following_error, "target - position, rad")
      .def_readonly("heartbeat_ns", &AxisSnapshot::heartbeat_ns, "monotonic time of the last heartbeat; -1 never")
      .def_readonly("nmt_state", &AxisSnapshot::nmt_state, "from the heartbeat; -1 never heard")
      .def_readonly("last_emcy", &AxisSnapshot::last_emcy, "error code of the last EMCY (0: none or reset)")
      .def_property_readonly("last_emcy_text", [](const AxisSnapshot& x) { return std::string(x.last_emcy_text); })
      .def_readonly("tpdos", &AxisSnapshot::tpdos)
      .def_readonly("has_feedback", &AxisSnapshot::has_feedback)
      .def_readonly("feedback_time", &AxisSnapshot::feedback_time, "stamp time base (s) of the SYNC the last TPDO1 answered")
      .def("__repr__", [](const AxisSnapshot& x) {
        char b[160];
        std::snprintf(b, sizeof b, "AxisSnapshot(cia402_state=DriveState.%s, position=%.6g, tpdos=%llu)",
                      py::cast(decode_state(x.statusword)).attr("name").cast<std::string>().c_str(), x.position,
                      static_cast<unsigned long long>(x.tpdos));
        return std::string(b);
      });

  py::class_<PySnapshot> sn(m, "Snapshot", "A consistent copy of the core's state and statistics (read-only).");
  sn.def_property_readonly("state", [](const PySnapshot& p) { return p.s.state; });
  const auto f = [&sn](const char* name, auto field) { ro(sn, name, field, &PySnapshot::s); };
  f("t_ns", &Snapshot::t_ns);
  f("state_seq", &Snapshot::state_seq);
  f("reason", &Snapshot::reason);
  f("waiting", &Snapshot::waiting);
  f("refused", &Snapshot::refused);
  f("last_refusal", &Snapshot::last_refusal);
  f("refused_tag", &Snapshot::refused_tag);
  f("following_tag", &Snapshot::following_tag);
  f("following_stream", &Snapshot::following_stream);
  f("command_seq", &Snapshot::command_seq);
  f("command_ok", &Snapshot::command_ok);
  f("command_text", &Snapshot::command_text);
  f("cyclic", &Snapshot::cyclic);
  f("enabling", &Snapshot::enabling);
  f("frames", &Snapshot::frames);
  f("bits", &Snapshot::bits);
  f("error_frames", &Snapshot::error_frames);
  f("syncs", &Snapshot::syncs);
  f("late_syncs", &Snapshot::late_syncs);
  f("missed_syncs", &Snapshot::missed_syncs);
  f("starved_periods", &Snapshot::starved_periods);
  f("bad_frames", &Snapshot::bad_frames);
  f("unknown_frames", &Snapshot::unknown_frames);
  f("last_bad_frame", &Snapshot::last_bad_frame);
  f("log_dropped", &Snapshot::log_dropped);
  f("rx_dropped", &Snapshot::rx_dropped);
  sn.def_property_readonly("axes", [](PySnapshot& p) {
        if (!p.axes) p.axes = py::make_tuple(p.s.axes[0], p.s.axes[1]);
        return p.axes;
      }, "(AxisSnapshot, AxisSnapshot)")
      .def_readonly("period_hist", &PySnapshot::period_hist, "each period's wake-up lateness (uint64 counts); None unless full")
      .def_property_readonly("period_hist_bin_s", [](const PySnapshot&) { return PERIOD_HIST_BIN_S; })
      .def_readonly("age_hist", &PySnapshot::age_hist, "setpoint age per RPDO while following (uint64 counts); None unless full")
      .def_property_readonly("age_hist_bin_s", [](const PySnapshot&) { return AGE_HIST_BIN_S; })
      .def("__repr__", [](const PySnapshot& p) {
        return "Snapshot(state=" + py::repr(py::cast(p.s.state)).cast<std::string>() +
               ", reason=" + py::repr(py::str(p.s.reason)).cast<std::string>() + ", syncs=" + std::to_string(p.s.syncs) +
               ", t_ns=" + std::to_string(p.s.t_ns) + ")";
      });
}

}  // namespace

void bind_core(py::module_& m) {
  m.attr("FLAG_ERROR") = static_cast<int>(FLAG_ERROR);
  m.attr("FLAG_RTR") = static_cast<int>(FLAG_RTR);
  m.attr("FLAG_EXTENDED") = static_cast<int>(FLAG_EXTENDED);
  m.attr("FLAG_TX") = static_cast<int>(FLAG_TX);
  m.attr("SYNC_OVERFLOW") = static_cast<int>(SYNC_OVERFLOW);

  bind_enums(m);
  bind_snapshot(m);

  py::class_<Bus>(m, "Bus", "A bus the core runs on (abstract: SimBus, SocketCanBus, testing.ScriptedBus).");

  py::class_<Config>(m, "Config")
      .def(py::init<>())
      .def_readwrite("period_s", &Config::period_s)
      .def_readwrite("watchdog_s", &Config::watchdog_s)
      .def_readwrite("following_error_limit", &Config::following_error_limit)
      .def_readwrite("heartbeat_timeout_s", &Config::heartbeat_timeout_s)
      .def_readwrite("feedback_timeout_s", &Config::feedback_timeout_s)
      .def_readwrite("rearm_tolerance", &Config::rearm_tolerance)
      .def_readwrite("starve_grace_s", &Config::starve_grace_s)
      .def_readwrite("state_timeout_s", &Config::state_timeout_s)
      .def_readwrite("master_heartbeat_s", &Config::master_heartbeat_s)
      .def_readwrite("master_node_id", &Config::master_node_id)
      .def_readwrite("bitrate", &Config::bitrate)
      .def_readwrite("wall_offset_s", &Config::wall_offset_s)
      .def("set_axis", [](Config& c, int i, const std::string& name, int node_id, double counts_per_rad,
                          int64_t zero_offset) {
             if (i < 0 || i >= N_AXES) throw py::index_error("axis index must be 0 or 1");
             if (name.size() >= sizeof c.axes[i].name) throw py::value_error("axis name too long: " + name);
             if (node_id < 1 || node_id > 127) throw py::value_error("node_id must lie in 1..127");
             if (!(counts_per_rad != 0.0) || !std::isfinite(counts_per_rad))
               throw py::value_error("counts_per_rad must be finite and non-zero");
             std::memcpy(c.axes[i].name, name.c_str(), name.size() + 1);
             c.axes[i].node_id = node_id;
             c.axes[i].counts_per_rad = counts_per_rad;
             c.axes[i].zero_offset = zero_offset;
           }, py::arg("i"), py::arg("name"), py::arg("node_id"), py::arg("counts_per_rad"), py::arg("zero_offset"))
      .def("axis", [](const Config& c, int i) {
             if (i < 0 || i >= N_AXES) throw py::index_error("axis index must be 0 or 1");
             const AxisConfig& a = c.axes[i];
             return py::make_tuple(std::string(a.name), a.node_id, a.counts_per_rad, a.zero_offset);
           }, py::arg("i"), "(name, node_id, counts_per_rad, zero_offset)")
      .def("set_limits", [](Config& c, const py::tuple& lo, const py::tuple& hi, double max_velocity,
                            double max_acceleration) {
             const auto l = pair_of(lo, "position_min"), h = pair_of(hi, "position_max");
             c.limits.position_min[0] = l.first, c.limits.position_min[1] = l.second;
             c.limits.position_max[0] = h.first, c.limits.position_max[1] = h.second;
             c.limits.max_velocity = max_velocity;
             c.limits.max_acceleration = max_acceleration;
           }, py::arg("position_min"), py::arg("position_max"), py::arg("max_velocity"), py::arg("max_acceleration"))
      .def("limits", [](const Config& c) {
             const Limits& l = c.limits;
             return py::make_tuple(py::make_tuple(l.position_min[0], l.position_min[1]),
                                   py::make_tuple(l.position_max[0], l.position_max[1]), l.max_velocity,
                                   l.max_acceleration);
           }, "(position_min, position_max, max_velocity, max_acceleration)");

  using Release = py::call_guard<py::gil_scoped_release>;
  py::class_<Core>(m, "Core")
      .def(py::init<Bus&, const Config&>(), py::arg("bus"), py::arg("cfg"), py::keep_alive<1, 2>())
      .def("step", &Core::step, py::arg("now_ns"), py::arg("sync_ns"), Release())
      .def("flush", &Core::flush, py::arg("now_ns"), Release())
      .def("configure", &Core::configure, py::arg("cfg"), Release())
      .def("command", [](Core& c, Command cmd, const std::string& text) {
             uint64_t seq;
             {
               py::gil_scoped_release nogil;
               seq = c.command(cmd, text.c_str());
             }
             if (!seq) throw std::runtime_error("command queue full");
             return seq;
           }, py::arg("command"), py::arg("text") = "", "queue a command; its sequence number (see wait_command)")
      .def("wait_command", [](const Core& c, uint64_t seq, double timeout_s) -> std::optional<py::tuple> {
             bool ok = false, done = false;
             std::string text;
             {
               py::gil_scoped_release nogil;
               const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(timeout_s);
               while (!(done = c.command_result(seq, ok, text)) && std::chrono::steady_clock::now() < deadline)
                 std::this_thread::sleep_for(std::chrono::microseconds(500));
             }
             if (!done) return std::nullopt;
             return py::make_tuple(ok, text);
           }, py::arg("seq"), py::arg("timeout_s"), "(ok, text) once command `seq` completed; None at the timeout")
      .def("submit_window", [](Core& c, const py::object& t, const py::object& pos, const py::object& vel,
                               const py::object& acc, uint64_t tag, uint64_t stream) {
             const WindowArrays w = window_arrays(t, pos, vel, acc);
             std::string why;
             {
               py::gil_scoped_release nogil;
               c.submit_window(w.t.data(), w.pos.data(), w.vel.data(), w.acc.data(), w.n, tag, stream, &why);
             }
             return why;
           }, py::arg("t"), py::arg("pos"), py::arg("vel"), py::arg("acc"), py::arg("tag") = 0,
           py::arg("stream") = 0, "'' when accepted, else why it was refused")
      .def("send_frame", [](Core& c, uint32_t id, const py::bytes& data, int flags) {
             const Frame f = make_frame(id, data, flags);
             py::gil_scoped_release nogil;
             return c.send_frame(f);
           }, py::arg("id"), py::arg("data"), py::arg("flags") = 0)
      .def("recv_frames", [](Core& c) {
             std::vector<Frame> v;
             {
               py::gil_scoped_release nogil;
               Frame f;
               while (c.recv_frame(f)) v.push_back(f);
             }
             return frames_out(v);
           }, "(t_ns, id, flags, data) of the frames for Python, drained")
      .def("pop_log", [](Core& c, size_t max) {
             std::vector<Frame> v;
             {
               py::gil_scoped_release nogil;
               Frame f;
               while (v.size() < max && c.pop_log(f)) v.push_back(f);
             }
             return frames_out(v);
           }, py::arg("max") = 100000, "(t_ns, id, flags, data) of frames sent (FLAG_TX) and received, in order")
      .def("open_log", [](Core& c, const std::string& path, double wall_offset_s, const std::string& channel,
                          double drain_s) {
             int e = 0;
             std::string why;
             {
               py::gil_scoped_release nogil;
               c.open_log(path, wall_offset_s, channel, drain_s, &e, &why);
             }
             if (e == EINVAL) throw py::value_error(why);
             if (e == EEXIST) throw std::runtime_error(why);
             if (e) raise_os_error(e, path);
           }, py::arg("path"), py::arg("wall_offset_s"), py::arg("channel"), py::arg("drain_s") = 0.05,
           "write every frame to `path` in candump format (truncated), stamped t_ns * 1e-9 + wall_offset_s; "
           "drain_s > 0: a native thread drains the log ring every drain_s, 0: flush_log does. OSError names "
           "the path")
      .def("flush_log", [](Core& c) {
             int e;
             {
               py::gil_scoped_release nogil;
               e = c.flush_log();
             }
             if (e) raise_os_error(e, c.log_path());
           }, "drain the log ring into the candump log and write it out now (OSError: a write failed)")
      .def("close_log", [](Core& c) {
             int e;
             {
               py::gil_scoped_release nogil;
               e = c.close_log();
             }
             if (e) raise_os_error(e, c.log_path());
           }, "the last frames written, the lost ones noted, fsync, closed (nothing when none is open; OSError: a "
              "write failed)")
      .def("wait_event", &Core::wait_event, py::arg("timeout_s"), Release(),
           "True when a frame for Python arrived or the state changed since the last wait (waits up to timeout_s)")
      .def("snapshot", [](const Core& c, bool full) {
             auto p = std::make_unique<PySnapshot>();
             std::unique_ptr<Timing> timing(full ? new Timing : nullptr);
             {
               py::gil_scoped_release nogil;
               c.snapshot(p->s, timing.get());
             }
             if (timing) {
               p->period_hist = hist(timing->period_hist);
               p->age_hist = hist(timing->age_hist);
             }
             return p;
           }, py::arg("full") = true, "a consistent copy; full: with the timing histograms");

  m.def("check_window", [](const py::object& t, const py::object& pos, const py::object& vel, const py::object& acc,
                           const py::tuple& position_min, const py::tuple& position_max, double max_velocity,
                           double max_acceleration, const std::vector<std::string>& names) {
          if (vel.is_none() || acc.is_none()) return std::string("every point needs positions, velocities and accelerations");
          if (names.size() != N_AXES) throw py::value_error("names needs 2 joint names");
          const WindowArrays w = window_arrays(t, pos, vel, acc);
          Limits l;
          const auto lo = pair_of(position_min, "position_min"), hi = pair_of(position_max, "position_max");
          l.position_min[0] = lo.first, l.position_min[1] = lo.second;
          l.position_max[0] = hi.first, l.position_max[1] = hi.second;
          l.max_velocity = max_velocity;
          l.max_acceleration = max_acceleration;
          const char* n[N_AXES] = {names[0].c_str(), names[1].c_str()};
          return check_window(w.t.data(), w.pos.data(), w.vel.data(), w.acc.data(), w.n, l, n);
        }, py::arg("t"), py::arg("pos"), py::arg("vel"), py::arg("acc"), py::arg("position_min"),
        py::arg("position_max"), py::arg("max_velocity"), py::arg("max_acceleration"), py::arg("names"),
        "'' when the window is safe, else the reason");
  m.def("window_from_cdr", [](const py::bytes& raw, const std::vector<std::string>& names) -> std::optional<py::tuple> {
          if (names.size() != N_AXES) throw py::value_error("names needs 2 joint names");
          const char* n[N_AXES] = {names[0].c_str(), names[1].c_str()};
          char* data = nullptr;
          py::ssize_t len = 0;
          if (PyBytes_AsStringAndSize(raw.ptr(), &data, &len) != 0) throw py::error_already_set();
          CdrWindow w;
          if (!window_from_cdr(reinterpret_cast<const uint8_t*>(data), static_cast<size_t>(len), n, w))
            return std::nullopt;
          const py::ssize_t rows = w.n;
          auto table = [rows](const std::vector<double>& v) {
            return py::array_t<double>({rows, static_cast<py::ssize_t>(N_AXES)}, v.data());
          };
          return py::make_tuple(py::array_t<double>(rows, w.t.data()), table(w.pos), table(w.vel), table(w.acc));
        }, py::arg("raw"), py::arg("names"),
        "(t, pos, vel, acc) of a serialized JointTrajectory of exactly these two joints (either order), every "
        "point with 2 positions, velocities and accelerations: pos/vel/acc (n, 2) in the order of names, t "
        "header.stamp + time_from_start in s. None for anything else (the Python reader names what is wrong)");
  m.def("sample_window", [](const py::object& t, const py::object& pos, const py::object& vel,
                            double at) -> std::optional<py::tuple> {
          const WindowArrays w = window_arrays(t, pos, vel, vel);
          py::array_t<double> p(N_AXES), v(N_AXES);
          if (!sample_window(w.t.data(), w.pos.data(), w.vel.data(), w.n, at, p.mutable_data(), v.mutable_data()))
            return std::nullopt;
          return py::make_tuple(p, v);
        }, py::arg("t"), py::arg("pos"), py::arg("vel"), py::arg("at"),
        "cubic Hermite (position, velocity) at `at`; None past the look-ahead");
}
