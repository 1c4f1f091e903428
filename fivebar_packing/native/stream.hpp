// trajectory_node's setpoint stream, native: serialised messages that Python computed ahead (a
// few motor periods at a time) are published each at its deadline by a thread that never takes
// the GIL, through rcl's own publish of serialised bytes on rclpy's publishers (by address). The
// node's Python then wakes once a batch, not once a motor period.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <deque>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "rcl_abi.hpp"

namespace fivebar {

// Published after a row, on another of the stream's publishers (cycle_event, suction).
struct StreamExtra {
  int row = 0;        // index in its batch
  int publisher = 0;  // index in the stream's publishers (0 is the rows' own)
  std::vector<uint8_t> data;
};

// The queue and its rule, without a thread or rcl (stepped in tests): rows in deadline order;
// at a wake the newest row that has come due is published and the older due ones are skipped
// (a late wake sends what is now, not a burst of the past), while every due row's extras are
// published, in order (an event is never lost to lateness).
class StreamQueue {
 public:
  // Rows (k, row_size) with ascending deadlines after every queued one; extras by row. '' when
  // queued, else what is wrong (nothing queued then).
  std::string submit(const std::vector<int64_t>& deadlines, const uint8_t* rows, size_t row_size,
                     std::vector<StreamExtra> extras);
  struct Out {
    int publisher;
    std::vector<uint8_t> data;
  };
  // What is due at now_ns, in publishing order, appended to `out`; returns the rows skipped.
  int take_due(int64_t now_ns, std::vector<Out>& out);
  int64_t next_deadline() const;  // INT64_MAX when empty
  int64_t queued_until() const { return last_deadline_; }  // the newest deadline queued; 0 none
  size_t queued() const;  // rows
  void clear();

 private:
  struct Batch {
    std::vector<int64_t> deadlines;
    std::vector<uint8_t> rows;
    size_t row_size = 0;
    std::vector<StreamExtra> extras;  // by row, ascending
    size_t next = 0;                  // first row not yet due
    size_t next_extra = 0;
  };
  std::deque<Batch> batches_;
  int64_t last_deadline_ = 0;
};

struct StreamCounters {
  uint64_t published = 0;  // rows
  uint64_t skipped = 0;    // rows past their deadline at a late wake, not sent
  uint64_t extras = 0;
  uint64_t failed = 0;  // rcl publish errors (a context shut down, ...)
  int last_error = 0;   // rcl's return code of the last failure
  uint64_t starved = 0;  // wakes that found the queue empty after it had held rows
};

// The publishing thread (SCHED_FIFO at `priority` where permitted, named setpoint-stream).
class SetpointStream {
 public:
  // publishers: rcl_publisher_t addresses (rclpy's Publisher.handle.pointer), alive until stop().
  // std::runtime_error when librcl is not loaded in this process.
  SetpointStream(std::vector<uintptr_t> publishers, int priority);
  ~SetpointStream();
  std::string submit(const std::vector<int64_t>& deadlines, const uint8_t* rows, size_t row_size,
                     std::vector<StreamExtra> extras);
  void start();
  void stop();  // joins the thread; nothing is published after it returns
  int64_t queued_until() const;
  StreamCounters counters() const;
  bool realtime() const { return realtime_.load(); }
  bool running() const { return running_.load(); }

 private:
  void run();
  std::vector<uintptr_t> publishers_;
  int priority_;
  RclPublishFn publish_ = nullptr;
  void (*reset_error_)() = nullptr;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  StreamQueue queue_;
  StreamCounters counters_;
  bool held_rows_ = false;
  std::atomic<bool> running_{false};
  std::atomic<bool> realtime_{false};
  std::thread thread_;
};

}  // namespace fivebar
