// The CAN log in candump format (`.log`), written by the core itself: every frame of the core's
// log ring, in python-can's CanutilsLogWriter's lines byte for byte, so that python-can's reader
// and can-utils' log2asc read it as they read the Python writer's:
//
//   (1734430000.123456) can0 201#0F00E8030000 T     sent by this master
//   (1734430000.123456) can0 181#3702E8030000 R     received
//   (1734430000.125000) can0 20000080#0000000000000000   an error frame (no direction)
//   (1734430000.127000) can0 723#R R                 a remote frame
//
// Stamps are t_ns * 1e-9 + wall_offset_s (the Python writer's time base), printed as "%f"; a stamp
// before the first frame's is written as the first frame's (python-can's rule). Frames the ring
// had no room for are noted beside the log, in `<path>.lost`, as the Python writer did.
//
// Threads: never the loop's. With drain_s > 0 a thread of its own (SCHED_OTHER, named can_log)
// drains the ring every drain_s; flush() drains it from the caller's thread (a stepped clock).
// Buffering: lines go into a 64 KiB buffer, written out with write(2) when it fills and at the end
// of every drain, so the file is at most one drain behind the core; fsync only at close (a clean
// close survives a power cut, a running log may lose its last seconds).
#pragma once

#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "frame.hpp"

namespace fivebar {

constexpr size_t CANLOG_MAX_CHANNEL = 64;   // bytes of the channel name in each line
constexpr double CANLOG_MAX_OFFSET_S = 1e12;  // |wall_offset_s| beyond this is no clock

// One candump line of `f` into out, its stamp already printed ("%f" of the seconds); its length.
// `out` holds at least CANLOG_MAX_LINE bytes.
constexpr size_t CANLOG_MAX_STAMP = 48;
constexpr size_t CANLOG_MAX_LINE = CANLOG_MAX_STAMP + CANLOG_MAX_CHANNEL + 48;
size_t candump_line(const Frame& f, const char* stamp, size_t stamp_len, const std::string& channel, char* out);

// The log itself: the file, its buffer, the drain thread. Every public call may come from any
// thread; they take turns on one mutex (the loop never does).
class CanLog {
 public:
  using Pop = std::function<bool(Frame&)>;  // one frame from the log ring; false when empty
  using Lost = std::function<uint64_t()>;   // frames the ring had no room for, since the core began
  CanLog(Pop pop, Lost lost) : pop_(std::move(pop)), lost_(std::move(lost)) {}
  ~CanLog() { close(); }
  CanLog(const CanLog&) = delete;
  CanLog& operator=(const CanLog&) = delete;

  // Open (truncate) `path`. 0 when open, else an errno (EEXIST: a log is open already, EINVAL:
  // a bad channel or offset, `why` says which; otherwise open(2)'s).
  int open(const std::string& path, double wall_offset_s, const std::string& channel, double drain_s,
           std::string* why);
  // Drain the ring into the file and write the buffer out. 0, or the errno of the first failed
  // write since open (the log stops writing then; close reports it again).
  int flush();
  // Stop the thread, drain the last frames, note the lost ones, fsync and close. 0 or an errno as
  // flush; nothing to do when not open.
  int close();
  bool is_open() const;
  std::string path() const;

 private:
  void run(double drain_s);
  void drain();       // the ring into the buffer, the lost ones into the note (mu_ held)
  void write_out();   // the buffer into the file (mu_ held)
  void note_lost(uint64_t lost, double stamp);

  Pop pop_;
  Lost lost_;
  std::mutex life_mu_;     // open and close, one at a time (close joins the thread)
  mutable std::mutex mu_;  // everything below: the drain thread and flush take turns
  std::condition_variable wake_;
  bool stop_ = false;
  std::thread thread_;
  int fd_ = -1;
  int error_ = 0;
  std::string path_, channel_;
  double wall_offset_s_ = 0.0;
  bool have_first_ = false;
  double first_ts_ = 0.0;
  uint64_t noted_lost_ = 0;
  std::vector<char> buf_;
  size_t used_ = 0;
  double cached_ts_ = 0.0;  // consecutive frames of one period share a stamp: printed once
  char cached_text_[CANLOG_MAX_STAMP] = "";
  size_t cached_len_ = 0;
};

}  // namespace fivebar
