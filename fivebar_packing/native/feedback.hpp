// can_bridge_node's feedback path, native: the setpoint messages taken (rcl, serialised), told
// apart by stream, read and handed to the motor core, and joint_states published from the core's
// feedback, all on a thread that never takes the GIL. The node's Python keeps the requests, the
// state reports and the refusal texts, at a few Hz.
#pragma once

#include <array>
#include <atomic>
#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <deque>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "core.hpp"
#include "rcl_abi.hpp"

namespace fivebar {

constexpr size_t STREAMS_KEPT = 16;   // identities remembered (a stream long gone is forgotten)
constexpr size_t REFUSALS_KEPT = 32;  // refusals waiting for Python to name them; older ones dropped
constexpr double MAX_TAKE_INTERVAL_S = 0.008;

// The core's number for a stream identity (header.frame_id): FNV-1a 64 of its bytes, never 0
// (which the core reports as 'no stream').
uint64_t stream_number(const uint8_t* s, size_t n);
// header.frame_id of a serialised message that starts with a std_msgs/Header (little-endian CDR);
// false when it has none whole.
bool peek_frame_id(const uint8_t* raw, size_t len, std::string& out);

struct TakeRefusal {
  uint64_t stream = 0;
  std::string why;           // the core's reason; '' when the message was unreadable (raw holds it)
  bool other_stream = false;  // refused while the core followed another stream
  std::vector<uint8_t> raw;
};

struct StreamSeen {
  uint64_t number = 0;
  std::string frame_id;
  uint64_t refused = 0;  // windows refused while another stream was followed
};

struct TakeCounters {
  uint64_t taken = 0;       // setpoint messages taken (every one, also those not submitted)
  uint64_t unreadable = 0;  // refused here: not a well-formed window of the two joints
  uint64_t submitted = 0;
  uint64_t refusals_dropped = 0;  // refusals Python did not drain in time (counted all the same)
};

// The take rule, without a thread or rcl (stepped in tests): of a take's messages, the newest of
// each stream; while the core follows one stream its own goes first and every other one after it
// (for the core to refuse, by name); else only one, as the core's mailbox holds one window: the
// stream followed last if it sent one, otherwise the stream of the last message.
class SetpointTake {
 public:
  explicit SetpointTake(const std::array<std::string, N_AXES>& names);
  // One take (messages oldest first) into core; period_s the motor period; now the core's
  // snapshot at this take (the stream it follows: a window submitted is taken up at its next
  // period, so one snapshot serves the whole take).
  void take(const std::vector<std::vector<uint8_t>>& messages, Core& core, double period_s, const Snapshot& now);
  double take_interval() const { return take_interval_; }  // a quarter of the followed look-ahead, at most 8 ms
  uint64_t followed() const { return followed_; }
  std::vector<StreamSeen> streams() const { return streams_; }
  std::vector<TakeRefusal> pop_refusals();
  TakeCounters counters() const { return counters_; }
  void follow(uint64_t stream);  // from the core's snapshot (0: following none)

 private:
  uint64_t identify(const std::vector<uint8_t>& raw);
  void submit(uint64_t stream, const std::vector<uint8_t>& raw, Core& core, double period_s);
  void refuse(TakeRefusal r);
  const char* names_[N_AXES];
  std::array<std::string, N_AXES> name_store_;
  std::vector<StreamSeen> streams_;  // first seen first
  std::deque<TakeRefusal> refusals_;
  TakeCounters counters_;
  uint64_t followed_ = 0, last_followed_ = 0;
  double take_interval_ = MAX_TAKE_INTERVAL_S;
};

// sensor_msgs/JointState from the core's feedback: a template (Python's JointStateCdr) with the
// stamp and the doubles patched in, once per new feedback time.
class JointStateFeed {
 public:
  JointStateFeed(std::vector<uint8_t> tmpl, size_t pos_at, size_t vel_at);  // invalid_argument if they do not fit
  // The message for `snap`, or nothing: a drive without feedback yet, or no new feedback time.
  std::optional<std::vector<uint8_t>> next(const Snapshot& snap);

 private:
  std::vector<uint8_t> tmpl_;
  size_t pos_at_, vel_at_;
  double last_t_ = 0.0;
};

struct FeedbackCounters {
  TakeCounters take;
  uint64_t wakes = 0;
  uint64_t joint_states = 0;  // published
  uint64_t failed = 0;        // rcl take or publish errors (a context shut down, ...)
  int last_error = 0;
};

// The thread: takes every take_interval, joint_states every feedback period (one wake for both
// where they nearly meet), SCHED_FIFO at `priority` where permitted, named bridge-feedback.
class FeedbackPath {
 public:
  // subscription, publisher: rcl addresses (rclpy's handle.pointer), alive until stop().
  // std::runtime_error when librcl is not loaded; std::invalid_argument for bad arguments.
  FeedbackPath(uintptr_t subscription, uintptr_t joint_states, const std::array<std::string, N_AXES>& names,
               JointStateFeed feed, double feedback_period_s, int priority);
  ~FeedbackPath();
  FeedbackPath(const FeedbackPath&) = delete;
  FeedbackPath& operator=(const FeedbackPath&) = delete;
  // The core fed (nullptr: none, nothing taken or published); returns once the thread no longer
  // uses the one before. The caller keeps `core` alive until the next attach or stop().
  void attach(Core* core);
  void set_active(bool active);  // setpoints go to the core only while active (lifecycle)
  void start();
  void stop();  // joins the thread; nothing is taken or published after it returns
  FeedbackCounters counters() const;
  std::vector<StreamSeen> streams() const;
  uint64_t followed() const;
  std::vector<TakeRefusal> pop_refusals();
  bool realtime() const { return realtime_.load(); }
  bool running() const { return running_.load(); }

 private:
  void run();
  void take_all(Core& core, const Snapshot& now);
  void publish_feedback(const Snapshot& now);
  uintptr_t subscription_, joint_states_;
  double feedback_period_s_;
  int priority_;
  RclTakeFn take_ = nullptr;
  RclPublishFn publish_ = nullptr;
  void (*reset_error_)() = nullptr;
  mutable std::mutex mu_;  // held by the thread while it uses the core; guards everything below
  std::condition_variable cv_;
  Core* core_ = nullptr;
  bool active_ = false;
  SetpointTake rule_;
  JointStateFeed feed_;
  FeedbackCounters counters_;
  SerializedMessage taken_{};  // taken into: malloc'd, grown by rmw through its allocator
  std::atomic<bool> running_{false};
  std::atomic<bool> realtime_{false};
  std::thread thread_;
};

}  // namespace fivebar
