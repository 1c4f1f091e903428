// Inside the core (core.hpp): its state, by seam, and which file holds each part.
//
//   core.cpp       the period: read, update, write; the settings taken
//   handover.cpp   every call from other threads: mailboxes, rings, the published snapshot
//   frames.cpp     frames in (decoded into the snapshot) and out (counted, logged)
//   window.cpp     window checks, sampling and adoption (the mailbox's newest taken, or refused)
//   walk.cpp       commands and the CiA 402 walk (enable, recover, close)
//   supervise.cpp  the fault checks and the fault itself, the period statistics
//   follow.cpp     the targets of each period and the RPDOs, SYNC and heartbeat that carry them
//   canlog.cpp     the candump log, written from the log ring on a thread of its own (not the loop's)
//
// Nothing on the step path allocates, logs or waits on a lock.
#pragma once

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <mutex>

#include "canlog.hpp"
#include "core.hpp"
#include "util.hpp"

namespace fivebar {

struct Window {
  int n = 0;
  uint64_t tag = 0, gen = 0;
  uint64_t stream = 0;  // the publisher it came from: while one is followed, no other is taken
  double t[MAX_WINDOW_POINTS];
  double pos[MAX_WINDOW_POINTS * N_AXES], vel[MAX_WINDOW_POINTS * N_AXES], acc[MAX_WINDOW_POINTS * N_AXES];
  double stamp() const { return t[0]; }
  double end() const { return t[n - 1]; }
  bool sample(double at, double p[N_AXES], double v[N_AXES]) const { return sample_window(t, pos, vel, n, at, p, v); }
};

// The refusal of a window from a stream other than the one followed (window.cpp).
std::string other_stream(uint64_t stream, uint64_t followed);

struct CmdMsg {
  Command c = Command::START_CYCLIC;
  uint64_t seq = 0;
  char text[256] = "";
};

struct CmdResult {
  uint64_t seq = 0;
  bool ok = true;
  char text[256] = "";
};
constexpr int N_RESULTS = 16;

// ---- hand-over (handover.cpp): producers lock among themselves; the loop only try_locks ----------
struct Handover {
  // Python's side
  std::mutex py_mu;  // Python-side calls: cfg_py, the refusals counted there, the command ring's producer side
  Config cfg_py;
  uint64_t py_refused = 0, py_refused_tag = 0, py_refusal_clock = 0;
  char py_last_refusal[256] = "";
  std::atomic<uint64_t> refusal_clock{0};  // orders the refusals of both sides
  uint64_t cmd_issued = 0;

  std::mutex cfg_mu;  // settings mailbox
  Config cfg_in;
  std::atomic<bool> cfg_new{false};

  std::mutex win_mu;  // window mailbox
  Window inbox;
  std::atomic<uint64_t> submit_gen{0};

  std::mutex tx_mu, rx_mu, log_mu;  // producer side of tx, consumer sides of rx and log
  SpscRing<Frame, TX_RING_SIZE> tx;
  SpscRing<Frame, RX_RING_SIZE> rx;
  SpscRing<Frame, LOG_RING_SIZE> log;
  std::atomic<uint64_t> log_lost{0};  // snap.log_dropped, for the CAN log's writer thread
  SpscRing<CmdMsg, CMD_RING_SIZE> cmds;
  int efd = -1;  // eventfd: readable when a frame for Python arrived or the state changed

  mutable std::mutex pub_mu;  // the published copy
  Snapshot pub;
  Timing pub_timing;
  uint64_t pub_refusal_clock = 0;
  CmdResult pub_results[N_RESULTS];

  // the loop's side
  uint64_t refusal_clock_loop = 0;
  CmdResult results[N_RESULTS];
  bool event_due = false;
};

// ---- the window in force and the one taken from the mailbox (window.cpp) -------------------------
struct WindowSlots {
  Window a, b;
  Window* window = &a;    // in force when has_window
  Window* incoming = &b;  // taken from the mailbox
  bool has_window = false, has_incoming = false;
  uint64_t taken_gen = 0, discard_gen = 0;
  int64_t fresh_ns = 0;  // SYNC time the window in force was taken at
};

// ---- commands and the CiA 402 walk (walk.cpp) ------------------------------------------------------
enum class Phase : uint8_t { NONE, RECOVER_WAIT, WALK, CLOSE_STOP, CLOSE_DISABLE };

// One drive's walk to Operation Enabled, a step per period.
struct AxisWalk {
  bool done = false;
  int iters = 0;
  int goal = -1;  // DriveState awaited; ANY_ON_PATH: any state on the path (or enabled); -1 none
  int reset_hold = 0;  // periods of controlword 0 left before the fault reset (rising edge of bit 7)
  int64_t deadline = 0;
  char step[48] = "";
};
constexpr int ANY_ON_PATH = -2;

struct WalkState {
  Phase phase = Phase::NONE;
  Command active = Command::START_CYCLIC;
  uint64_t active_seq = 0;
  int64_t phase_deadline = 0, walk_start = 0;
  int disable_left = 0;
  bool keep_cyclic = false;  // DISABLE: the stop-and-disable phases end in INIT with cyclic on
  AxisWalk axes[N_AXES];
};

// ---- supervision (supervise.cpp) -------------------------------------------------------------------
struct Supervision {
  bool pending = false;  // a fault from a frame or a send, acted on at the next check
  char pending_reason[256] = "";
  uint64_t sync_at_fb[N_AXES] = {0, 0};  // SYNCs sent when each axis last fed back
  int64_t last_sync_ns = -1;
};

// ---- the cyclic output (follow.cpp) ----------------------------------------------------------------
struct Cyclic {
  double commanded_velocity[N_AXES] = {0, 0};
  bool quick_stop = false;
  uint8_t counter = 0;  // SYNC counter, 1..SYNC_OVERFLOW
  double last_sync_stamp = 0.0;
  int64_t last_hb_ns = -1;
};

struct Core::Impl {
  explicit Impl(Bus& b, const Config& c) : bus(b), cfg(c) { mail.cfg_py = c; }

  Bus& bus;
  Config cfg;     // the settings in force (the loop's)
  Snapshot snap;  // live state and statistics, published at the end of each step
  Timing timing;
  Handover mail;
  WindowSlots win;
  WalkState walk;
  Supervision sup;
  Cyclic cyc;
  // The candump log's writer (canlog.cpp): the log ring's consumer while open. Last, so that its
  // thread ends before the ring it drains goes.
  CanLog canlog{[this](Frame& f) {
                  std::lock_guard<std::mutex> g(mail.log_mu);
                  return mail.log.pop(f);
                },
                [this] { return mail.log_lost.load(std::memory_order_relaxed); }};

  // ---- the period (core.cpp) ----
  void read(int64_t now, int64_t sync_ns);
  void update(int64_t now, int64_t sync_ns);
  void write(int64_t now, int64_t sync_ns);
  void take_config();

  // ---- hand-over, loop side (handover.cpp) ----
  void publish(int64_t now);

  // ---- frames (frames.cpp) ----
  void receive(int64_t now);
  void send_queued(int64_t now);
  bool send(int64_t now, uint32_t id, const uint8_t* data, uint8_t len, uint8_t flags = 0);
  void on_frame(Frame& f, int64_t now);
  void count(const Frame& f);
  void to_log(const Frame& f);
  void to_python(const Frame& f);
  void bad_frame(const char* why);
  int axis_of_node(uint32_t node) const;

  // ---- window (window.cpp) ----
  void take_window();
  void take_up(int64_t sync_ns, double t_bus);  // the newest window taken: adopted or refused
  void adopt(int64_t sync_ns);
  void drop_window();
  void refuse(const char* reason, uint64_t tag);
  bool check_continuity(const Window& w, double t, char* err, size_t n) const;

  // ---- commands and the walk (walk.cpp) ----
  void take_commands(int64_t now);
  void run_phase(int64_t now);
  void start_walk(int64_t now);
  int walk_axis(int i, int64_t now, char* err, size_t n);
  void fail_walk(const char* text);
  void begin_stop(int64_t now, State end, const char* what, bool keep_cyclic);
  void complete(bool ok, const char* text);

  // ---- supervision (supervise.cpp) ----
  void period_stats(int64_t now, int64_t sync_ns);
  void check_faults(int64_t now);
  void raise(const char* reason);
  void enter_fault(const char* reason, bool suffix = true);
  void set_state(State s, const char* reason);
  bool heartbeat_lost(int i, int64_t now, const int64_t* since, char* out, size_t n) const;

  // ---- following (follow.cpp) ----
  void targets(int64_t sync_ns);
  void follow(int64_t sync_ns, double t_bus);
  void send_cycle(int64_t now, int64_t sync_ns);
  void heartbeat(int64_t now);

  // ---- shared helpers ----
  double stamp_time(int64_t t_ns) const { return static_cast<double>(t_ns) * 1e-9 + cfg.wall_offset_s; }
  int tpdo_limit() const {
    return std::max(2, static_cast<int>(round_even(cfg.feedback_timeout_s / cfg.period_s)));
  }
  void who(int i, char* out, size_t n) const { fmt(out, n, "%s (node %d)", cfg.axes[i].name, cfg.axes[i].node_id); }
  bool faulted() const { return snap.state == State::FAULT || snap.state == State::CLOSED; }
  bool walking() const { return walk.phase == Phase::WALK; }
  bool moving() const {
    for (const AxisSnapshot& a : snap.axes)
      if (std::fabs(a.velocity) > MOVING_RAD_S) return true;
    return false;
  }
};

}  // namespace fivebar
