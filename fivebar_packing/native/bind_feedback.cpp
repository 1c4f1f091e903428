// Python face of can_bridge_node's native feedback path (feedback.hpp), and of its take rule and
// joint_states feed for stepped tests (testing.SetpointTake, testing.JointStateFeed).
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <array>
#include <stdexcept>
#include <string>
#include <vector>

#include "feedback.hpp"

namespace py = pybind11;
using namespace fivebar;

namespace {

std::array<std::string, N_AXES> joint_names(const std::vector<std::string>& names) {
  if (names.size() != N_AXES) throw py::value_error("names needs 2 joint names");
  return {names[0], names[1]};
}

py::bytes to_bytes(const std::vector<uint8_t>& v) {
  return py::bytes(reinterpret_cast<const char*>(v.data()), v.size());
}

std::vector<uint8_t> from_bytes(const py::bytes& b) {
  const std::string s = b;
  return std::vector<uint8_t>(s.begin(), s.end());
}

py::dict take_counters(const TakeCounters& c) {
  py::dict d;
  d["taken"] = c.taken;
  d["unreadable"] = c.unreadable;
  d["submitted"] = c.submitted;
  d["refusals_dropped"] = c.refusals_dropped;
  return d;
}

// [(number, frame_id, refused)]; frame_id decoded as UTF-8, bad bytes replaced
py::list streams_out(const std::vector<StreamSeen>& v) {
  py::list l;
  for (const StreamSeen& s : v) {
    PyObject* text = PyUnicode_DecodeUTF8(s.frame_id.data(), static_cast<py::ssize_t>(s.frame_id.size()), "replace");
    if (text == nullptr) throw py::error_already_set();
    const py::str frame_id = py::reinterpret_steal<py::str>(text);
    l.append(py::make_tuple(s.number, frame_id, s.refused));
  }
  return l;
}

// [(stream, why, other_stream, raw or None)]
py::list refusals_out(const std::vector<TakeRefusal>& v) {
  py::list l;
  for (const TakeRefusal& r : v)
    l.append(py::make_tuple(r.stream, r.why, r.other_stream, r.why.empty() ? py::object(to_bytes(r.raw)) : py::none()));
  return l;
}

JointStateFeed make_feed(const py::bytes& tmpl, size_t pos_at, size_t vel_at) {
  try {
    return JointStateFeed(from_bytes(tmpl), pos_at, vel_at);
  } catch (const std::invalid_argument& e) {
    throw py::value_error(e.what());
  }
}

}  // namespace

void bind_feedback(py::module_& m) {
  py::class_<FeedbackPath>(m, "FeedbackPath",
                           "can_bridge_node's setpoint takes and joint_states, on a native thread (rcl).")
      .def(py::init([](uintptr_t subscription, uintptr_t joint_states, const std::vector<std::string>& names,
                       const py::bytes& joint_state_template, size_t pos_at, size_t vel_at, double feedback_period_s,
                       int priority) {
             try {
               return new FeedbackPath(subscription, joint_states, joint_names(names),
                                       make_feed(joint_state_template, pos_at, vel_at), feedback_period_s, priority);
             } catch (const std::invalid_argument& e) {
               throw py::value_error(e.what());
             }
           }),
           py::arg("subscription"), py::arg("joint_states"), py::arg("names"), py::arg("joint_state_template"),
           py::arg("pos_at"), py::arg("vel_at"), py::arg("feedback_period_s"), py::arg("priority") = 15,
           "subscription, joint_states: rclpy handle.pointer of the setpoint subscription and the joint_states "
           "publisher, alive until stop(); the template and its offsets from ros.cdr.JointStateCdr")
      .def(
          "attach", [](FeedbackPath& f, Core* core) { f.attach(core); }, py::arg("core").none(true),
          py::call_guard<py::gil_scoped_release>(),
          "the core fed (None: none); returns once the thread no longer uses the one before. The caller keeps "
          "the core alive until the next attach or stop()")
      .def("set_active", &FeedbackPath::set_active, py::arg("active"), py::call_guard<py::gil_scoped_release>(),
           "setpoints go to the core only while active")
      .def("start", &FeedbackPath::start, py::call_guard<py::gil_scoped_release>())
      .def("stop", &FeedbackPath::stop, py::call_guard<py::gil_scoped_release>())
      .def_property_readonly("realtime", &FeedbackPath::realtime)
      .def_property_readonly("running", &FeedbackPath::running)
      .def_property_readonly("followed", &FeedbackPath::followed, "the stream the core follows (0: none)")
      .def(
          "counters",
          [](const FeedbackPath& f) {
            FeedbackCounters c;
            {
              py::gil_scoped_release nogil;
              c = f.counters();
            }
            py::dict d = take_counters(c.take);
            d["wakes"] = c.wakes;
            d["joint_states"] = c.joint_states;
            d["failed"] = c.failed;
            d["last_error"] = c.last_error;
            return d;
          },
          "messages taken, unreadable, submitted; refusals dropped; wakes; joint_states published; rcl failures")
      .def(
          "streams", [](const FeedbackPath& f) { return streams_out(f.streams()); },
          "[(number, frame_id, windows refused while another was followed)], first seen first")
      .def(
          "pop_refusals", [](FeedbackPath& f) { return refusals_out(f.pop_refusals()); },
          "[(stream, the core's reason, refused as another stream, raw bytes when unreadable else None)]");
}

void bind_feedback_testing(py::module_& t) {
  t.def(
      "stream_number",
      [](const py::bytes& frame_id) {
        const std::string s = frame_id;
        return stream_number(reinterpret_cast<const uint8_t*>(s.data()), s.size());
      },
      py::arg("frame_id"), "the core's number of a stream identity (its UTF-8 bytes)");
  py::class_<SetpointTake>(t, "SetpointTake", "The feedback path's take rule, without a thread or rcl.")
      .def(py::init([](const std::vector<std::string>& names) { return new SetpointTake(joint_names(names)); }),
           py::arg("names"))
      .def(
          "take",
          [](SetpointTake& s, const std::vector<py::bytes>& messages, Core& core, double period_s) {
            std::vector<std::vector<uint8_t>> raw;
            raw.reserve(messages.size());
            for (const py::bytes& b : messages) raw.push_back(from_bytes(b));
            py::gil_scoped_release nogil;
            Snapshot now;
            core.snapshot(now);
            s.take(raw, core, period_s, now);
          },
          py::arg("messages"), py::arg("core"), py::arg("period_s"), "one take of these messages, oldest first")
      .def_property_readonly("take_interval", &SetpointTake::take_interval)
      .def_property_readonly("followed", &SetpointTake::followed)
      .def("streams", [](const SetpointTake& s) { return streams_out(s.streams()); })
      .def("pop_refusals", [](SetpointTake& s) { return refusals_out(s.pop_refusals()); })
      .def("counters", [](const SetpointTake& s) { return take_counters(s.counters()); });
  py::class_<JointStateFeed>(t, "JointStateFeed", "joint_states from a core's snapshot, without a thread or rcl.")
      .def(py::init(&make_feed), py::arg("joint_state_template"), py::arg("pos_at"), py::arg("vel_at"))
      .def(
          "next",
          [](JointStateFeed& f, const Core& core) -> py::object {
            Snapshot snap;
            core.snapshot(snap);
            std::optional<std::vector<uint8_t>> msg = f.next(snap);
            return msg ? py::object(to_bytes(*msg)) : py::object(py::none());
          },
          py::arg("core"), "the message for the core's feedback now; None without new feedback");
}
