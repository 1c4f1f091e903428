// The motor-rate core: one CANopen CiA 402 master period as a function of (time, frames received),
// producing the frames to send. No clock, no socket, no thread and no Python inside: the loop
// thread (loop.hpp) and the buses (socketcan.hpp, sim.hpp) are thin shells around `step`, and a
// test calls `step` directly to run the cell period by period.
//
// Threads: `step`/`flush` run on one thread (the loop, or a test). Every other public call is made
// from other threads (Python, GIL released) and never makes the loop wait: windows and settings
// pass through try-locked mailboxes, commands and frames through SPSC rings, state comes out as a
// snapshot the loop publishes under a lock it only try_locks.
//
// Inside, one period is read (frames in, Python's frames out, settings and commands taken), update
// (the CiA 402 walk, the fault checks, the window sampled into targets) and write (RPDOs, SYNC,
// heartbeat, the snapshot published). The parts live along their seams: core_impl.hpp says which
// file holds which.
#pragma once

#include <atomic>
#include <cstdint>
#include <mutex>
#include <string>

#include "cia402.hpp"
#include "frame.hpp"

namespace fivebar {

constexpr int N_AXES = 2;
constexpr int MAX_WINDOW_POINTS = 256;
constexpr int PERIOD_HIST_BINS = 1000;   // 10 us bins: 0..10 ms late, the last bin holds the rest
constexpr double PERIOD_HIST_BIN_S = 10e-6;
constexpr int AGE_HIST_BINS = 1000;      // 0.1 ms bins: 0..100 ms setpoint age, the last holds the rest
constexpr double AGE_HIST_BIN_S = 100e-6;
constexpr double MOVING_RAD_S = 0.05;    // above this a fault quick-stops rather than holds
constexpr uint8_t SYNC_OVERFLOW = 240;   // 0x1019: the SYNC counter runs 1..240
constexpr size_t LOG_RING_SIZE = 16384;  // frames sent and received, for the log writer (canlog.hpp, or Python)
constexpr size_t RX_RING_SIZE = 4096;    // frames for Python (SDO answers, NMT, EMCY, ...)
constexpr size_t TX_RING_SIZE = 256;     // frames Python queued to send
constexpr size_t CMD_RING_SIZE = 64;

enum class State : uint8_t { INIT = 0, READY, FOLLOWING, FAULT, CLOSED };
const char* state_name(State s);  // "init", "ready", "following", "fault", "closed" (in command texts)

struct AxisConfig {
  char name[32] = "";
  int node_id = 1;
  double counts_per_rad = 10000.0 / 6.283185307179586;  // signed: direction * cpr * gear / 2 pi
  int64_t zero_offset = 0;                              // count at theta = 0
};

struct Limits {
  double position_min[N_AXES] = {-1e6, -1e6};
  double position_max[N_AXES] = {1e6, 1e6};
  double max_velocity = 6.0;       // rad/s
  double max_acceleration = 40.0;  // rad/s^2
};

struct Config {
  AxisConfig axes[N_AXES];
  Limits limits;
  double period_s = 0.002;
  double watchdog_s = 0.1;
  double following_error_limit = 0.2;  // rad
  double heartbeat_timeout_s = 0.35;
  double feedback_timeout_s = 0.05;
  double rearm_tolerance = 0.02;  // rad
  double starve_grace_s = 0.04;
  double state_timeout_s = 0.5;   // each step of the CiA 402 walk
  double master_heartbeat_s = 0.1;  // this master's heartbeat producer (the drives consume it: 0x1016); 0 off
  int master_node_id = 127;
  int bitrate = 1000000;
  double wall_offset_s = 0.0;     // window stamps are in (monotonic + wall_offset_s) seconds
};

enum class Command : uint8_t {
  START_CYCLIC = 1,  // after NMT start: SYNC and RPDOs every period (controlword disable voltage, targets at the actual positions)
  ENABLE,            // walk both drives to Operation Enabled, then READY ('drives enabled, holding')
  RECOVER,           // from FAULT: wait up to heartbeat_timeout_s for heartbeat and TPDO, fault reset, walk, READY
  CLOSE,             // quick stop if moving (<= 1 s), disable voltage for 3 periods, cyclic off, CLOSED
  RAISE_FAULT,       // a fault raised from outside (text in the command), acted on in the next period
  DISABLE,           // as CLOSE, but cyclic stays on and the core ends in INIT: ENABLE may follow (lifecycle deactivate)
};

struct AxisSnapshot {
  uint16_t statusword = 0;
  uint16_t controlword = 0;
  int32_t position_counts = 0;
  int32_t velocity_counts = 0;
  double position = 0.0;  // rad, unwrapped
  double velocity = 0.0;  // rad/s
  double target = 0.0;    // rad, last target sent
  double following_error = 0.0;  // target - position, rad
  int64_t heartbeat_ns = -1;     // monotonic time of the last heartbeat; -1 never
  int nmt_state = -1;            // from the heartbeat; -1 never heard
  uint16_t last_emcy = 0;        // error code of the last EMCY (0: none or reset)
  char last_emcy_text[64] = "";  // '0x1000 Generic Error' (+ ' (reset)' after a reset), '' none
  uint64_t tpdos = 0;
  bool has_feedback = false;
  double feedback_time = 0.0;    // stamp time base (s) of the SYNC the last TPDO1 answered
};

struct Snapshot {
  int64_t t_ns = 0;          // time of the step that wrote it
  State state = State::INIT;
  uint64_t state_seq = 0;    // +1 at every state change
  char reason[256] = "";
  char waiting[192] = "";    // why READY still holds
  uint64_t refused = 0;
  char last_refusal[256] = "";
  uint64_t refused_tag = 0;  // tag of the window last refused
  uint64_t following_tag = 0;  // tag of the window in force (0: none)
  uint64_t following_stream = 0;  // stream of the window in force (0: none, or a caller that names none)
  uint64_t command_seq = 0;  // commands completed
  bool command_ok = true;    // outcome of the last completed command
  char command_text[256] = "";
  bool cyclic = false;
  bool enabling = false;
  uint64_t frames = 0, bits = 0;  // every frame sent and received; bits with worst-case stuffing
  uint64_t error_frames = 0, syncs = 0, late_syncs = 0, missed_syncs = 0, starved_periods = 0;
  uint64_t bad_frames = 0;   // short or malformed frames from a drive
  uint64_t unknown_frames = 0;
  char last_bad_frame[160] = "";
  uint64_t log_dropped = 0;  // frames the log ring had no room for
  uint64_t rx_dropped = 0;   // frames for Python the ring had no room for
  AxisSnapshot axes[N_AXES];
};

// The timing histograms, published beside the snapshot and copied out only when asked for.
struct Timing {
  uint64_t period_hist[PERIOD_HIST_BINS] = {};  // wake-up lateness of each period
  uint64_t age_hist[AGE_HIST_BINS] = {};        // SYNC time minus the stamp of the window in force, per RPDO while following
};

class Core {
 public:
  Core(Bus& bus, const Config& cfg);

  // ---- from other threads -------------------------------------------------------------
  // Check a window (check_window below) and hand it to the loop; the loop takes the newest one
  // at its next period. False: refused (counted, reason in `why` and the snapshot). Times in the
  // stamp time base, arrays (n, 2) row-major. `stream` names the publisher: while FOLLOWING one,
  // a window of another stream is refused here, before it can displace the followed one's.
  bool submit_window(const double* t, const double* pos, const double* vel, const double* acc, int n,
                     uint64_t tag, uint64_t stream, std::string* why);
  void configure(const Config& cfg);  // limits and timeouts; taken whole at the next period
  // Queue a command; its completion shows as snapshot().command_seq reaching the returned number.
  uint64_t command(Command c, const char* text = "");
  bool send_frame(const Frame& f);    // a non-cyclic frame (SDO, NMT) from Python, sent at the next period
  bool recv_frame(Frame& f);          // frames for Python (SDO answers, NMT, heartbeats, EMCY, unknown ids)
  bool pop_log(Frame& f);             // every frame sent and received, in order (no log open: see open_log)
  void snapshot(Snapshot& out, Timing* timing = nullptr) const;  // a consistent copy (with the histograms)
  // Outcome of command `seq` once completed (false while pending; for a command too old to be
  // remembered, the outcome of the last one completed).
  bool command_result(uint64_t seq, bool& ok, std::string& text) const;
  // Wait up to timeout_s for a frame for Python or a state change since the last wait; true if one came.
  bool wait_event(double timeout_s) const;
  // The CAN log in candump format, written by the core (canlog.hpp): while open, it drains the log
  // ring (drain_s > 0: on a thread of its own every drain_s; 0: at each flush_log). False: not
  // opened, *err the errno (EEXIST one is open, EINVAL a bad argument, else open(2)'s), `why` the text.
  bool open_log(const std::string& path, double wall_offset_s, const std::string& channel, double drain_s,
                int* err, std::string* why);
  int flush_log();  // the ring drained into the file and written out now; 0 or the first write's errno
  int close_log();  // the last frames, the lost ones noted, fsync, closed; 0 or an errno (as flush_log)
  std::string log_path() const;  // of the log open, or last opened ('' none)

  // ---- the loop thread (or a test) ------------------------------------------------------
  // One period: read every frame, send Python's frames, act on commands, check faults, sample
  // the window at `sync_ns` (the SYNC instant, the deadline the loop woke for), send both RPDOs
  // and the SYNC (and the master heartbeat when due). `now_ns` is when the loop actually woke.
  void step(int64_t now_ns, int64_t sync_ns);
  // Non-cyclic traffic only (no SYNC, no RPDO, no time checks): Python's frames out, received
  // frames in. A test stepping the core calls it after each frame it sends so that SDO answers
  // come back without a period passing.
  void flush(int64_t now_ns);
  int64_t period_ns() const;  // the period of the settings in force (what the loop thread sleeps)

  ~Core();
  Core(const Core&) = delete;
  Core& operator=(const Core&) = delete;

 private:
  struct Impl;
  Impl* impl_;
};

// ---- window checks and sampling (also Python's, drives/setpoints.py delegates here) -----------
// The semantics the Python checks had: finite fields, increasing times, positions within
// the limits, |velocity| <= max_velocity, |acceleration| <= max_acceleration, and on each cubic
// Hermite segment the peak velocity at most 1.5 max_velocity. Returns "" when safe, else the
// reason (the texts of setpoints.py's SetpointError messages).
std::string check_window(const double* t, const double* pos, const double* vel, const double* acc, int n,
                         const Limits& limits, const char* const names[N_AXES]);
// Cubic Hermite position and velocity at t; false past the look-ahead's end (+1e-9).
bool sample_window(const double* t, const double* pos, const double* vel, int n, double at,
                   double out_pos[N_AXES], double out_vel[N_AXES]);

// The text canopen gives an EMCY: '0x%04X <description>' (just the code when none matches).
void emcy_text(uint16_t code, char* out, size_t n);

// Bits of a classic CAN frame with an 11-bit id and n data bytes, interframe space included,
// with worst-case bit stuffing.
inline int frame_bits(int n_data) { return 47 + 8 * n_data + (34 + 8 * n_data - 1) / 4; }

}  // namespace fivebar
