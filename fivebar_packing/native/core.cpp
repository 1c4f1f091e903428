// The motor-rate core: the Python bridge's cycle (canbus/bridge.py) and window checks
// (core/drive.py) in C++. Nothing on the step path allocates, logs or waits on a lock.
#include "core.hpp"

#include <poll.h>
#include <sys/eventfd.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdarg>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <limits>

namespace fivebar {

namespace {

constexpr double INT32_SPAN = 4294967296.0;

// snprintf through a wrapper: the texts are cut at the buffer, by design.
__attribute__((format(printf, 3, 4))) void fmt(char* out, size_t n, const char* f, ...) {
  va_list ap;
  va_start(ap, f);
  std::vsnprintf(out, n, f, ap);
  va_end(ap);
}

// Python's repr of a float (shortest round-trip), as the bridge's f-strings print the limits.
struct PyFloat {
  char s[40];
};
PyFloat pyf(double x) {
  PyFloat r{};
  if (!std::isfinite(x)) {
    fmt(r.s, sizeof r.s, "%s", std::isnan(x) ? "nan" : (x > 0 ? "inf" : "-inf"));
    return r;
  }
  int p = 1;
  for (; p < 17; ++p) {
    fmt(r.s, sizeof r.s, "%.*e", p - 1, x);
    if (std::strtod(r.s, nullptr) == x) break;
  }
  fmt(r.s, sizeof r.s, "%.*e", p - 1, x);
  const int exp10 = std::atoi(std::strchr(r.s, 'e') + 1);
  if (exp10 >= -4 && exp10 < 16) {
    fmt(r.s, sizeof r.s, "%.*f", std::max(0, p - 1 - exp10), x);
    if (!std::strchr(r.s, '.')) std::strncat(r.s, ".0", sizeof r.s - std::strlen(r.s) - 1);
  } else {
    fmt(r.s, sizeof r.s, "%.*g", p, x);  // '1e+16', '1.5e-05' as Python writes them
  }
  return r;
}

// Python's round(): half to even (the default floating-point rounding mode).
double round_even(double x) { return std::nearbyint(x); }

int64_t to_ns(double s) { return std::llround(s * 1e9); }

int hist_bin(double x, double width, int bins) {
  const double b = x / width;
  if (!(b > 0)) return 0;
  return b >= bins - 1 ? bins - 1 : static_cast<int>(b);
}

int32_t to_counts(const AxisConfig& a, double theta) {
  const double c = round_even(static_cast<double>(a.zero_offset) + theta * a.counts_per_rad);
  if (!std::isfinite(c)) return 0;  // unreachable for checked windows; no UB if it were
  double m = std::fmod(c, INT32_SPAN);  // exact
  if (m >= 2147483648.0) m -= INT32_SPAN;
  if (m < -2147483648.0) m += INT32_SPAN;
  return static_cast<int32_t>(m);
}

double to_rad(const AxisConfig& a, int32_t counts, const double* near) {
  double c = static_cast<double>(static_cast<int64_t>(counts) - a.zero_offset);
  if (near) c += INT32_SPAN * round_even((*near * a.counts_per_rad - c) / INT32_SPAN);
  return c / a.counts_per_rad;
}

uint16_t rd16(const uint8_t* d) { return static_cast<uint16_t>(d[0] | (d[1] << 8)); }
int32_t rd32(const uint8_t* d) {
  const uint32_t u = static_cast<uint32_t>(d[0]) | (static_cast<uint32_t>(d[1]) << 8) |
                     (static_cast<uint32_t>(d[2]) << 16) | (static_cast<uint32_t>(d[3]) << 24);
  int32_t v;
  std::memcpy(&v, &u, 4);
  return v;
}

struct PathStep {
  DriveState from;
  uint16_t cmd;
  DriveState goal;
  const char* name;
};
// cia402.ENABLE_PATH: the command that takes each state one step towards Operation Enabled.
constexpr PathStep ENABLE_PATH[] = {
    {DriveState::FAULT, CW_FAULT_RESET, DriveState::SWITCH_ON_DISABLED, "fault reset"},
    {DriveState::SWITCH_ON_DISABLED, CW_SHUTDOWN, DriveState::READY_TO_SWITCH_ON, "shutdown"},
    {DriveState::READY_TO_SWITCH_ON, CW_SWITCH_ON, DriveState::SWITCHED_ON, "switch on"},
    {DriveState::SWITCHED_ON, CW_ENABLE_OPERATION, DriveState::OPERATION_ENABLED, "enable operation"},
    {DriveState::QUICK_STOP_ACTIVE, CW_DISABLE_VOLTAGE, DriveState::SWITCH_ON_DISABLED, "disable voltage"},
};
constexpr int ENABLE_PATH_LEN = sizeof ENABLE_PATH / sizeof ENABLE_PATH[0];

const PathStep* path_step(DriveState s) {
  for (const PathStep& p : ENABLE_PATH)
    if (p.from == s) return &p;
  return nullptr;
}

}  // namespace

// ---- free functions --------------------------------------------------------------------------

const char* state_name(State s) {
  switch (s) {
    case State::INIT: return "init";
    case State::READY: return "ready";
    case State::FOLLOWING: return "following";
    case State::FAULT: return "fault";
    case State::CLOSED: return "closed";
  }
  return "?";
}

DriveState decode_state(uint16_t sw) {
  static constexpr struct { uint16_t mask, value; DriveState state; } patterns[] = {
      {0x4F, 0x00, DriveState::NOT_READY_TO_SWITCH_ON}, {0x4F, 0x40, DriveState::SWITCH_ON_DISABLED},
      {0x6F, 0x21, DriveState::READY_TO_SWITCH_ON},     {0x6F, 0x23, DriveState::SWITCHED_ON},
      {0x6F, 0x27, DriveState::OPERATION_ENABLED},      {0x6F, 0x07, DriveState::QUICK_STOP_ACTIVE},
      {0x4F, 0x0F, DriveState::FAULT_REACTION_ACTIVE},  {0x4F, 0x08, DriveState::FAULT},
  };
  for (const auto& p : patterns)
    if ((sw & p.mask) == p.value) return p.state;
  return DriveState::NOT_READY_TO_SWITCH_ON;
}

const char* drive_state_name(DriveState s) {
  switch (s) {
    case DriveState::NOT_READY_TO_SWITCH_ON: return "not ready to switch on";
    case DriveState::SWITCH_ON_DISABLED: return "switch on disabled";
    case DriveState::READY_TO_SWITCH_ON: return "ready to switch on";
    case DriveState::SWITCHED_ON: return "switched on";
    case DriveState::OPERATION_ENABLED: return "operation enabled";
    case DriveState::QUICK_STOP_ACTIVE: return "quick stop active";
    case DriveState::FAULT_REACTION_ACTIVE: return "fault reaction active";
    case DriveState::FAULT: return "fault";
  }
  return "?";
}

void emcy_text(uint16_t code, char* out, size_t n) {
  // canopen.emcy.EmcyError.DESCRIPTIONS, first match wins.
  static constexpr struct { uint16_t code, mask; const char* desc; } table[] = {
      {0x0000, 0xFF00, "Error Reset / No Error"}, {0x1000, 0xFF00, "Generic Error"},
      {0x2000, 0xF000, "Current"},                {0x3000, 0xF000, "Voltage"},
      {0x4000, 0xF000, "Temperature"},            {0x5000, 0xFF00, "Device Hardware"},
      {0x6000, 0xF000, "Device Software"},        {0x7000, 0xFF00, "Additional Modules"},
      {0x8000, 0xF000, "Monitoring"},             {0x9000, 0xFF00, "External Error"},
      {0xF000, 0xFF00, "Additional Functions"},   {0xFF00, 0xFF00, "Device Specific"},
  };
  for (const auto& e : table) {
    if ((code & e.mask) == e.code) {
      fmt(out, n, "0x%04X %s", code, e.desc);
      return;
    }
  }
  fmt(out, n, "0x%04X", code);
}

bool sample_window(const double* t, const double* pos, const double* vel, int n, double at, double out_pos[N_AXES],
                   double out_vel[N_AXES]) {
  if (n <= 0 || at > t[n - 1] + 1e-9) return false;
  if (at <= t[0] || n == 1) {
    for (int j = 0; j < N_AXES; ++j) out_pos[j] = pos[j], out_vel[j] = vel[j];
    return true;
  }
  // np.searchsorted(t, at, side='right') - 1, at most n - 2
  int k = static_cast<int>(std::upper_bound(t, t + n, at) - t) - 1;
  k = std::min(k, n - 2);
  const double h = t[k + 1] - t[k], s = (at - t[k]) / h, s2 = s * s, s3 = s2 * s;
  const double h00 = 2 * s3 - 3 * s2 + 1, h10 = s3 - 2 * s2 + s, h01 = -2 * s3 + 3 * s2, h11 = s3 - s2;
  const double d00 = 6 * s2 - 6 * s, d10 = 3 * s2 - 4 * s + 1, d01 = -6 * s2 + 6 * s, d11 = 3 * s2 - 2 * s;
  for (int j = 0; j < N_AXES; ++j) {
    const double p0 = pos[k * N_AXES + j], p1 = pos[(k + 1) * N_AXES + j];
    const double v0 = vel[k * N_AXES + j], v1 = vel[(k + 1) * N_AXES + j];
    out_pos[j] = h00 * p0 + h10 * h * v0 + h01 * p1 + h11 * h * v1;
    out_vel[j] = (d00 * p0 + d01 * p1) / h + d10 * v0 + d11 * v1;
  }
  return true;
}

std::string check_window(const double* t, const double* pos, const double* vel, const double* acc, int n,
                         const Limits& limits, const char* const names[N_AXES]) {
  char buf[320];
  if (n <= 0) return "no points";
  const struct { const char* what; const double* a; int len; } fields[] = {
      {"time", t, n}, {"positions", pos, n * N_AXES}, {"velocities", vel, n * N_AXES}, {"accelerations", acc, n * N_AXES}};
  for (const auto& f : fields)
    for (int i = 0; i < f.len; ++i)
      if (!std::isfinite(f.a[i])) return std::string("non-finite ") + f.what;
  for (int i = 1; i < n; ++i)
    if (!(t[i] - t[i - 1] > 0)) return "look-ahead times are not increasing";
  for (int j = 0; j < N_AXES; ++j) {
    double lo = pos[j], hi = pos[j], vmax = 0, amax = 0;
    for (int i = 0; i < n; ++i) {
      lo = std::min(lo, pos[i * N_AXES + j]);
      hi = std::max(hi, pos[i * N_AXES + j]);
      vmax = std::max(vmax, std::fabs(vel[i * N_AXES + j]));
      amax = std::max(amax, std::fabs(acc[i * N_AXES + j]));
    }
    if (lo < limits.position_min[j] || hi > limits.position_max[j]) {
      fmt(buf, sizeof buf, "%s position %.4g..%.4g rad outside %g..%g rad", names[j], lo, hi, limits.position_min[j],
          limits.position_max[j]);
      return buf;
    }
    if (vmax > limits.max_velocity) {
      fmt(buf, sizeof buf, "%s velocity %.4g rad/s over the limit %g rad/s", names[j], vmax, limits.max_velocity);
      return buf;
    }
    if (amax > limits.max_acceleration) {
      fmt(buf, sizeof buf, "%s acceleration %.4g rad/s^2 over the limit %g rad/s^2", names[j], amax,
          limits.max_acceleration);
      return buf;
    }
  }
  // The bus follows the look-ahead by cubic Hermite interpolation: on each segment the velocity
  // a s^2 + b s + v0 (s in 0..1) may exceed the limit by check_continuity's 50 % at most. The
  // worst segment is named as numpy's argmax (non-finite peaks count as infinite) would.
  const double allowed = 1.5 * limits.max_velocity;
  int worst_seg = -1, worst_joint = 0;
  double worst = -1, worst_peak = 0;
  for (int k = 0; k + 1 < n; ++k) {
    for (int j = 0; j < N_AXES; ++j) {
      const double d = (pos[(k + 1) * N_AXES + j] - pos[k * N_AXES + j]) / (t[k + 1] - t[k]);
      const double v0 = vel[k * N_AXES + j], v1 = vel[(k + 1) * N_AXES + j];
      const double a = 3 * (v0 + v1) - 6 * d, b = 6 * d - 4 * v0 - 2 * v1;
      double s = -b / (2 * a);
      if (!std::isfinite(s)) s = 0.0;
      s = std::min(1.0, std::max(0.0, s));
      const double peak = std::max(std::fabs((a * s + b) * s + v0), std::fabs(v1));
      const bool bad = !(peak <= allowed);
      const double rank = std::isfinite(peak) ? peak : std::numeric_limits<double>::infinity();
      if (bad && rank > worst) worst = rank, worst_peak = peak, worst_seg = k, worst_joint = j;
    }
  }
  if (worst_seg >= 0) {
    char p[32];
    if (std::isnan(worst_peak)) fmt(p, sizeof p, "nan");
    else fmt(p, sizeof p, "%.4g", worst_peak);
    fmt(buf, sizeof buf, "%s look-ahead moves at %s rad/s between points %d and %d (at most %.4g rad/s): a jump in "
        "the look-ahead", names[worst_joint], p, worst_seg, worst_seg + 1, allowed);
    return buf;
  }
  return "";
}

// ---- the core --------------------------------------------------------------------------------

namespace {

struct Window {
  int n = 0;
  uint64_t tag = 0, gen = 0;
  double t[MAX_WINDOW_POINTS];
  double pos[MAX_WINDOW_POINTS * N_AXES], vel[MAX_WINDOW_POINTS * N_AXES], acc[MAX_WINDOW_POINTS * N_AXES];
  double stamp() const { return t[0]; }
  double end() const { return t[n - 1]; }
  bool sample(double at, double p[N_AXES], double v[N_AXES]) const { return sample_window(t, pos, vel, n, at, p, v); }
};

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

// One drive's walk to Operation Enabled, a step per period.
struct Walk {
  bool done = false;
  int iters = 0;
  int goal = -1;  // DriveState awaited; ANY_ON_PATH: any state on the path (or enabled); -1 none
  int reset_hold = 0;  // periods of controlword 0 left before the fault reset (rising edge of bit 7)
  int64_t deadline = 0;
  char step[48] = "";
};
constexpr int ANY_ON_PATH = -2;

enum class Phase : uint8_t { NONE, RECOVER_WAIT, WALK, CLOSE_STOP, CLOSE_DISABLE };

}  // namespace

struct Core::Impl {
  explicit Impl(Bus& b, const Config& c) : bus(b), cfg(c), cfg_py(c) {}

  Bus& bus;
  Config cfg;  // the loop's

  // ---- hand-over (producers lock among themselves; the loop only try_locks) ----
  std::mutex py_mu;  // Python-side calls: cfg_py, the refusals counted there, the command ring's producer side
  Config cfg_py;
  uint64_t py_refused = 0, py_refused_tag = 0, py_refusal_clock = 0;
  char py_last_refusal[256] = "";
  std::atomic<uint64_t> refusal_clock{0};  // orders the refusals of both sides
  uint64_t cmd_issued = 0;

  std::mutex cfg_mu;
  Config cfg_in;
  std::atomic<bool> cfg_new{false};

  std::mutex win_mu;
  Window inbox;
  std::atomic<uint64_t> submit_gen{0};

  std::mutex tx_mu, rx_mu, log_mu;  // producer side of tx, consumer sides of rx and log
  SpscRing<Frame, TX_RING_SIZE> tx;
  SpscRing<Frame, RX_RING_SIZE> rx;
  SpscRing<Frame, LOG_RING_SIZE> log;
  SpscRing<CmdMsg, CMD_RING_SIZE> cmds;
  int efd = -1;

  mutable std::mutex pub_mu;
  Snapshot pub;
  uint64_t pub_refusal_clock = 0;
  CmdResult pub_results[N_RESULTS];

  // ---- the loop's own state ----
  Snapshot snap;  // live state and statistics, published at the end of each step
  uint64_t refusal_clock_loop = 0;
  CmdResult results[N_RESULTS];
  bool event_due = false;

  Window win_a, win_b;
  Window* window = &win_a;    // in force when has_window
  Window* incoming = &win_b;  // taken from the mailbox
  bool has_window = false, has_incoming = false;
  uint64_t taken_gen = 0, discard_gen = 0;
  int64_t fresh_ns = 0;  // SYNC time the window in force was taken at
  double commanded_velocity[N_AXES] = {0, 0};
  bool quick_stop = false;
  bool pending = false;
  char pending_reason[256] = "";
  uint64_t sync_at_fb[N_AXES] = {0, 0};
  uint8_t counter = 0;
  double last_sync_stamp = 0.0;
  int64_t last_sync_ns = -1, last_hb_ns = -1;

  Phase phase = Phase::NONE;
  Command active = Command::START_CYCLIC;
  uint64_t active_seq = 0;
  int64_t phase_deadline = 0, walk_start = 0;
  int disable_left = 0;
  Walk walk[N_AXES];

  // ---- helpers ----
  double stamp_time(int64_t t_ns) const { return static_cast<double>(t_ns) * 1e-9 + cfg.wall_offset_s; }
  int tpdo_limit() const {
    return std::max(2, static_cast<int>(round_even(cfg.feedback_timeout_s / cfg.period_s)));
  }
  void who(int i, char* out, size_t n) const { fmt(out, n, "%s (node %d)", cfg.axes[i].name, cfg.axes[i].node_id); }
  bool faulted() const { return snap.state == State::FAULT || snap.state == State::CLOSED; }
  bool walking() const { return phase == Phase::WALK; }
  bool moving() const {
    for (const AxisSnapshot& a : snap.axes)
      if (std::fabs(a.velocity) > MOVING_RAD_S) return true;
    return false;
  }

  void set_state(State s, const char* reason) {
    if (s != snap.state) ++snap.state_seq;
    snap.state = s;
    fmt(snap.reason, sizeof snap.reason, "%s", reason);
    event_due = true;
  }

  void complete(bool ok, const char* text) {
    CmdResult& r = results[active_seq % N_RESULTS];
    r.seq = active_seq;
    r.ok = ok;
    fmt(r.text, sizeof r.text, "%s", text);
    snap.command_seq = active_seq;
    snap.command_ok = ok;
    fmt(snap.command_text, sizeof snap.command_text, "%s", text);
    phase = Phase::NONE;
    snap.enabling = false;
    event_due = true;
  }

  void refuse(const char* reason, uint64_t tag) {
    ++snap.refused;
    fmt(snap.last_refusal, sizeof snap.last_refusal, "%s", reason);
    snap.refused_tag = tag;
    refusal_clock_loop = refusal_clock.fetch_add(1) + 1;
  }

  // A fault from a frame or a send: acted on at the next fault check (bridge.fault()).
  void raise(const char* reason) {
    if (faulted() || pending) return;
    pending = true;
    fmt(pending_reason, sizeof pending_reason, "%s", reason);
  }

  void drop_window() {
    has_window = false;
    has_incoming = false;
    discard_gen = std::max(taken_gen, submit_gen.load(std::memory_order_acquire));  // the mailbox's too
    snap.following_tag = 0;
  }

  // bridge._enter_fault: both axes, because the linkage couples them.
  void enter_fault(const char* reason, bool suffix = true) {
    const bool mv = moving();
    quick_stop = mv;
    if (mv)
      for (AxisSnapshot& a : snap.axes) a.controlword = CW_QUICK_STOP;
    // at rest: hold at the last target with the drive enabled (the faulted one is off anyway)
    drop_window();
    commanded_velocity[0] = commanded_velocity[1] = 0.0;
    char full[256];
    fmt(full, sizeof full, "%s%s", reason, !suffix ? "" : mv ? "; quick stop on both axes" : "; holding both axes");
    set_state(State::FAULT, full);
    if (phase == Phase::WALK || phase == Phase::RECOVER_WAIT) complete(false, full);
  }

  // ---- frames ----
  void count(const Frame& f) {
    ++snap.frames;
    snap.bits += static_cast<uint64_t>(frame_bits(std::min<int>(f.len, 8)));
  }
  void to_log(const Frame& f) {
    if (!log.push(f)) ++snap.log_dropped;
  }
  void to_python(const Frame& f) {
    if (!rx.push(f)) ++snap.rx_dropped;
    event_due = true;
  }
  void bad_frame(const char* why) {
    ++snap.bad_frames;
    fmt(snap.last_bad_frame, sizeof snap.last_bad_frame, "%s", why);
  }

  bool send(int64_t now, uint32_t id, const uint8_t* data, uint8_t len, uint8_t flags = 0) {
    Frame f;
    f.t_ns = now;
    f.id = id;
    f.len = len;
    f.flags = static_cast<uint8_t>(flags & ~FLAG_TX);
    std::memcpy(f.data, data, std::min<size_t>(len, 8));
    if (!bus.send(f)) {
      char r[256];
      fmt(r, sizeof r, "CAN send failure: %s", bus.error());
      raise(r);
      return false;
    }
    f.flags |= FLAG_TX;
    to_log(f);
    count(f);
    return true;
  }

  int axis_of_node(uint32_t node) const {
    for (int i = 0; i < N_AXES; ++i)
      if (static_cast<uint32_t>(cfg.axes[i].node_id) == node) return i;
    return -1;
  }

  void on_frame(Frame& f, int64_t now) {
    f.t_ns = now;
    f.flags = static_cast<uint8_t>(f.flags & ~FLAG_TX);
    if (f.len > 8) f.len = 8;
    to_log(f);
    count(f);
    char r[256], w[64];
    if (f.flags & FLAG_ERROR) {
      ++snap.error_frames;
      fmt(r, sizeof r, "error frame on the bus (id 0x%X)", f.id);
      raise(r);
      to_python(f);
      return;
    }
    const uint32_t fc = f.id & 0x780, node = f.id & 0x7F;
    const int i = (f.flags & (FLAG_EXTENDED | FLAG_RTR)) || f.id > 0x7FF ? -1 : axis_of_node(node);
    if (i < 0 || (fc != COB_TPDO1 && fc != COB_TPDO2 && fc != COB_EMCY && fc != COB_SDO_TX && fc != COB_HEARTBEAT)) {
      ++snap.unknown_frames;
      fmt(snap.last_bad_frame, sizeof snap.last_bad_frame, "unknown frame id 0x%X (%d bytes%s)", f.id, f.len,
          f.flags & FLAG_RTR ? ", RTR" : "");
      to_python(f);
      return;
    }
    AxisSnapshot& a = snap.axes[i];
    if (f.len < 6 || (fc != COB_TPDO1 && fc != COB_TPDO2)) who(i, w, sizeof w);  // not for every TPDO
    if (fc == COB_TPDO1) {
      if (f.len < 6) {
        fmt(r, sizeof r, "TPDO1 0x%X from %s: %d bytes, want 6 (statusword, position)", f.id, w, f.len);
        return bad_frame(r);
      }
      a.statusword = rd16(f.data);
      a.position_counts = rd32(f.data + 2);
      a.position = to_rad(cfg.axes[i], a.position_counts, a.tpdos ? &a.position : nullptr);
      a.feedback_time = last_sync_stamp;  // CSP drives latch at the SYNC; the TPDO answers the last one
      sync_at_fb[i] = snap.syncs;
      ++a.tpdos;
      a.has_feedback = true;
    } else if (fc == COB_TPDO2) {
      if (f.len < 4) {
        fmt(r, sizeof r, "TPDO2 0x%X from %s: %d bytes, want 4 (velocity)", f.id, w, f.len);
        return bad_frame(r);
      }
      a.velocity_counts = rd32(f.data);
      a.velocity = a.velocity_counts / cfg.axes[i].counts_per_rad;
    } else {
      to_python(f);
      if (fc == COB_HEARTBEAT) {
        if (f.len < 1) {
          fmt(r, sizeof r, "heartbeat 0x%X from %s: no data", f.id, w);
          return bad_frame(r);
        }
        a.heartbeat_ns = now;
        a.nmt_state = f.data[0] & 0x7F;
      } else if (fc == COB_EMCY) {
        if (f.len < 2) {
          fmt(r, sizeof r, "EMCY 0x%X from %s: %d bytes, want 8", f.id, w, f.len);
          return bad_frame(r);
        }
        const uint16_t code = rd16(f.data);
        a.last_emcy = code;
        if (code == 0) {
          if (a.last_emcy_text[0]) std::strncat(a.last_emcy_text, " (reset)", sizeof a.last_emcy_text - std::strlen(a.last_emcy_text) - 1);
          return;
        }
        emcy_text(code, a.last_emcy_text, sizeof a.last_emcy_text);
        fmt(r, sizeof r, "EMCY %s from %s", a.last_emcy_text, w);
        raise(r);
      }
    }
  }

  void receive(int64_t now) {
    Frame f;
    while (bus.recv(f)) on_frame(f, now);
  }

  void send_queued(int64_t now) {
    Frame f;
    while (tx.pop(f)) send(now, f.id, f.data, f.len, f.flags);
  }

  // ---- commands ----
  void take_config() {
    if (!cfg_new.load(std::memory_order_acquire) || !cfg_mu.try_lock()) return;
    cfg = cfg_in;
    cfg_new.store(false, std::memory_order_relaxed);
    cfg_mu.unlock();
  }

  void start_walk(int64_t now) {
    phase = Phase::WALK;
    snap.enabling = true;
    quick_stop = false;
    walk_start = now;
    for (int i = 0; i < N_AXES; ++i) {
      walk[i] = Walk{};
      walk[i].deadline = now + to_ns(cfg.state_timeout_s);
      snap.axes[i].target = snap.axes[i].position;
    }
  }

  void take_commands(int64_t now) {
    CmdMsg m;
    char t[256];
    while (phase == Phase::NONE && cmds.pop(m)) {
      active = m.c;
      active_seq = m.seq;
      switch (m.c) {
        case Command::START_CYCLIC:
          snap.cyclic = snap.state != State::CLOSED;
          complete(snap.cyclic, snap.cyclic ? "cyclic started" : "closed");
          break;
        case Command::RAISE_FAULT:
          if (faulted()) {
            fmt(t, sizeof t, "not raised, already %s: %s", state_name(snap.state), m.text);
            complete(true, t);
          } else {
            raise(m.text[0] ? m.text : "fault raised");
            complete(true, pending_reason);
          }
          break;
        case Command::ENABLE:
          if (snap.state != State::INIT) {
            if (snap.state == State::FAULT)  // e.g. a drive's EMCY before the walk: say whose, and why
              fmt(t, sizeof t, "enable: in fault: %s", snap.reason);
            else
              fmt(t, sizeof t, "enable: %s", snap.state == State::CLOSED ? "closed" : "already enabled");
            complete(snap.state == State::READY || snap.state == State::FOLLOWING, t);
          } else if (!snap.cyclic) {
            complete(false, "enable: cyclic not started");
          } else {
            start_walk(now);
          }
          break;
        case Command::RECOVER:
          if (snap.state != State::FAULT) {
            fmt(t, sizeof t, "nothing to recover: %s", state_name(snap.state));
            complete(true, t);
          } else if (!snap.cyclic) {
            complete(false, "recover: cyclic not started");
          } else {
            phase = Phase::RECOVER_WAIT;
            phase_deadline = now + to_ns(cfg.heartbeat_timeout_s);  // a drive just cleared may need a heartbeat period
          }
          break;
        case Command::CLOSE:
          if (snap.state == State::CLOSED) {
            complete(true, "already closed");
          } else {
            const bool mv = moving();
            quick_stop = quick_stop || mv;
            drop_window();
            snap.enabling = false;
            set_state(State::CLOSED, mv ? "shutting down: quick stop" : "shutting down");
            if (!snap.cyclic) {
              complete(true, snap.reason);
            } else {
              phase = Phase::CLOSE_STOP;
              phase_deadline = now + to_ns(1.0);
            }
          }
          break;
      }
    }
  }

  // One period of a drive's walk: 0 going on, 1 operation enabled, -1 failed (text in err).
  int walk_axis(int i, int64_t now, char* err, size_t n) {
    Walk& w = walk[i];
    AxisSnapshot& a = snap.axes[i];
    if (w.done) return 1;
    char who_[64];
    who(i, who_, sizeof who_);
    const PyFloat timeout = pyf(cfg.state_timeout_s);
    if (!a.has_feedback) {
      if (now <= w.deadline) return 0;
      fmt(err, n, "%s: no TPDO after NMT start within %s s", who_, timeout.s);
      return -1;
    }
    const DriveState s = decode_state(a.statusword);
    if (w.reset_hold > 0) {
      if (--w.reset_hold == 0) {
        a.controlword = CW_FAULT_RESET;
        w.goal = static_cast<int>(DriveState::SWITCH_ON_DISABLED);
        w.deadline = now + to_ns(cfg.state_timeout_s);
      }
      return 0;
    }
    if (w.goal != -1) {
      const bool reached = w.goal == ANY_ON_PATH ? path_step(s) || s == DriveState::OPERATION_ENABLED
                                                 : s == static_cast<DriveState>(w.goal);
      if (!reached) {
        if (now <= w.deadline) return 0;
        char extra[96] = "";
        if (a.last_emcy_text[0]) fmt(extra, sizeof extra, "; last EMCY %s", a.last_emcy_text);
        fmt(err, n, "%s: %s: no transition within %s s (statusword 0x%04X, %s%s)", who_, w.step, timeout.s,
            a.statusword, drive_state_name(s), extra);
        return -1;
      }
      w.goal = -1;
    }
    if (s == DriveState::OPERATION_ENABLED) {
      w.done = true;
      return 1;
    }
    if (w.iters++ >= ENABLE_PATH_LEN + 2) {
      fmt(err, n, "%s: did not reach operation enabled", who_);
      return -1;
    }
    const PathStep* p = path_step(s);
    if (!p) {
      fmt(w.step, sizeof w.step, "leaving %s", drive_state_name(s));
      w.goal = ANY_ON_PATH;
      w.deadline = now + to_ns(cfg.state_timeout_s);
      return 0;
    }
    fmt(w.step, sizeof w.step, "%s", p->name);
    if (p->cmd == CW_FAULT_RESET) {
      a.controlword = CW_DISABLE_VOLTAGE;
      w.reset_hold = 2;
      return 0;
    }
    a.controlword = p->cmd;
    w.goal = static_cast<int>(p->goal);
    w.deadline = now + to_ns(cfg.state_timeout_s);
    return 0;
  }

  // Never heard counts as lost at once, or once the timeout has passed since `since`.
  bool heartbeat_lost(int i, int64_t now, const int64_t* since, char* out, size_t n) const {
    const AxisSnapshot& a = snap.axes[i];
    const int64_t limit = to_ns(cfg.heartbeat_timeout_s);
    if (a.heartbeat_ns >= 0 ? now - a.heartbeat_ns <= limit : since && now - *since <= limit) return false;
    char who_[64], age[48];
    who(i, who_, sizeof who_);
    if (a.heartbeat_ns < 0) fmt(age, sizeof age, "never");
    else fmt(age, sizeof age, "%.3f s ago", (now - a.heartbeat_ns) * 1e-9);
    fmt(out, n, "heartbeat timeout: %s last heard %s (limit %s s)", who_, age, pyf(cfg.heartbeat_timeout_s).s);
    return true;
  }

  void run_phase(int64_t now) {
    char err[256];
    switch (phase) {
      case Phase::NONE: break;
      case Phase::RECOVER_WAIT: {
        char silent[256] = "";
        const int64_t limit = to_ns(cfg.heartbeat_timeout_s);
        for (int pass = 0; pass < 2; ++pass) {
          for (int i = 0; i < N_AXES; ++i) {
            const AxisSnapshot& a = snap.axes[i];
            const bool bad = pass == 0 ? a.heartbeat_ns < 0 || now - a.heartbeat_ns > limit
                                       : snap.syncs - sync_at_fb[i] > static_cast<uint64_t>(tpdo_limit());
            if (!bad) continue;
            char w[64];
            who(i, w, sizeof w);
            const size_t len = std::strlen(silent);
            fmt(silent + len, sizeof silent - len, "%s%s: still no %s", len ? "; " : "", w,
                pass == 0 ? "heartbeat" : "TPDO");
          }
        }
        if (!silent[0]) start_walk(now);
        else if (now > phase_deadline) complete(false, silent);
        if (phase != Phase::WALK) break;
      }
        [[fallthrough]];
      case Phase::WALK: {
        for (int i = 0; i < N_AXES; ++i) {
          if (heartbeat_lost(i, now, &walk_start, err, sizeof err)) return fail_walk(err);
        }
        int done = 0;
        for (int i = 0; i < N_AXES; ++i) {
          const int r = walk_axis(i, now, err, sizeof err);
          if (r < 0) return fail_walk(err);
          done += r;
        }
        for (AxisSnapshot& a : snap.axes) a.target = a.position;
        if (done < N_AXES) break;
        quick_stop = false;
        drop_window();
        snap.waiting[0] = '\0';
        if (active == Command::RECOVER) {
          for (AxisSnapshot& a : snap.axes) a.last_emcy = 0, a.last_emcy_text[0] = '\0';
          set_state(State::READY, "recovered: drives enabled, holding at the actual position");
        } else {
          set_state(State::READY, "drives enabled, holding");
        }
        complete(true, snap.reason);
        break;
      }
      case Phase::CLOSE_STOP:
        if (moving() && now <= phase_deadline) break;
        quick_stop = false;
        phase = Phase::CLOSE_DISABLE;
        disable_left = 3;
        [[fallthrough]];
      case Phase::CLOSE_DISABLE:
        for (AxisSnapshot& a : snap.axes) a.controlword = CW_DISABLE_VOLTAGE, a.target = a.position;
        break;
    }
  }

  void fail_walk(const char* text) {
    // The walk's own failure: state FAULT with exactly its text.
    const bool mv = moving();
    quick_stop = mv;
    if (mv)
      for (AxisSnapshot& a : snap.axes) a.controlword = CW_QUICK_STOP;
    drop_window();
    set_state(State::FAULT, text);
    complete(false, text);
  }

  // ---- bridge._check_faults ----
  void check_faults(int64_t now) {
    if (pending) {
      pending = false;
      if (!faulted()) enter_fault(pending_reason);
    }
    if (faulted() || walking() || snap.state == State::INIT) return;
    char w[64], r[256];
    for (int i = 0; i < N_AXES; ++i) {
      const AxisSnapshot& a = snap.axes[i];
      who(i, w, sizeof w);
      if (a.statusword & SW_FAULT) {
        char emcy[96] = "";
        if (a.last_emcy_text[0]) fmt(emcy, sizeof emcy, ", EMCY %s", a.last_emcy_text);
        fmt(r, sizeof r, "%s reports a fault (statusword 0x%04X%s)", w, a.statusword, emcy);
        return enter_fault(r);
      }
      if (heartbeat_lost(i, now, nullptr, r, sizeof r)) return enter_fault(r);
      // Counted in SYNCs sent, not in wall time: a stall of the whole host delays the SYNCs as
      // much as the answers and is not the drive's fault.
      const uint64_t silent = snap.syncs - sync_at_fb[i];
      if (silent > static_cast<uint64_t>(tpdo_limit())) {
        fmt(r, sizeof r, "TPDO silence: no feedback from %s for %llu SYNC periods (limit %s s)", w,
            static_cast<unsigned long long>(silent), pyf(cfg.feedback_timeout_s).s);
        return enter_fault(r);
      }
      const double fe = a.target - a.position;
      if (std::fabs(fe) > cfg.following_error_limit) {
        fmt(r, sizeof r, "following error %+.4f rad on %s (limit %s rad)", fe, w, pyf(cfg.following_error_limit).s);
        return enter_fault(r);
      }
    }
    if (snap.state == State::FOLLOWING && now - fresh_ns > to_ns(cfg.watchdog_s)) {
      if (std::max(std::fabs(commanded_velocity[0]), std::fabs(commanded_velocity[1])) > MOVING_RAD_S) {
        fmt(r, sizeof r, "watchdog: no fresh setpoint within %s s", pyf(cfg.watchdog_s).s);
        enter_fault(r);
      } else {  // a pause at rest stopped nothing: hold, and follow again once the stream is back
        drop_window();
        fmt(snap.waiting, sizeof snap.waiting, "watchdog: no fresh setpoint within %s s, holding at rest",
            pyf(cfg.watchdog_s).s);
        set_state(State::READY, snap.waiting);
      }
    }
  }

  // ---- bridge._follow ----
  bool check_continuity(const Window& w, double t, char* err, size_t n) const {
    double p[N_AXES], v[N_AXES];
    if (!w.sample(t, p, v)) {
      fmt(err, n, "stale: look-ahead ends %.4f s before the bus time", t - w.end());
      return false;
    }
    const double allowed = 1.5 * cfg.limits.max_velocity * cfg.period_s + 1e-6;
    int worst = -1;
    double step = -1;
    for (int j = 0; j < N_AXES; ++j) {
      const double d = std::fabs(p[j] - snap.axes[j].target);
      if (d > step) step = d, worst = j;
    }
    if (step > allowed) {
      fmt(err, n, "%s jumps %.4g rad in one period (at most %.4g rad)", cfg.axes[worst].name, step, allowed);
      return false;
    }
    return true;
  }

  void take_window() {
    const uint64_t gen = submit_gen.load(std::memory_order_acquire);
    if (gen == taken_gen || !win_mu.try_lock()) return;
    Window* dst = incoming;
    dst->n = inbox.n;
    dst->tag = inbox.tag;
    dst->gen = inbox.gen;
    const size_t m = static_cast<size_t>(inbox.n);
    std::memcpy(dst->t, inbox.t, m * sizeof(double));
    std::memcpy(dst->pos, inbox.pos, m * N_AXES * sizeof(double));
    std::memcpy(dst->vel, inbox.vel, m * N_AXES * sizeof(double));
    std::memcpy(dst->acc, inbox.acc, m * N_AXES * sizeof(double));
    taken_gen = inbox.gen;
    win_mu.unlock();
    has_incoming = dst->gen > discard_gen;
  }

  void adopt(int64_t sync_ns) {
    std::swap(window, incoming);
    has_window = true;
    has_incoming = false;
    fresh_ns = sync_ns;
    snap.following_tag = window->tag;
  }

  void follow(int64_t sync_ns, double t_bus) {
    char err[256];
    take_window();
    if (has_incoming) {
      const Window& nw = *incoming;
      has_incoming = false;
      if (nw.stamp() > t_bus + 2 * cfg.period_s) {
        // A stream's first point is now, never periods after this SYNC: taken, such a window
        // would hold the targets at its first point and refuse the real stream as out of order.
        fmt(err, sizeof err, "from the future: stamped %.4f s after the bus time", nw.stamp() - t_bus);
        refuse(err, nw.tag);
      } else if (!has_window || nw.stamp() > window->stamp()) {
        if (snap.state == State::READY) {
          // Re-arming: only a stream that starts where the cranks are is taken up.
          double p[N_AXES], v[N_AXES], off = std::numeric_limits<double>::infinity();
          if (nw.sample(t_bus, p, v))
            off = std::max(std::fabs(p[0] - snap.axes[0].position), std::fabs(p[1] - snap.axes[1].position));
          if (off <= cfg.rearm_tolerance) {
            adopt(sync_ns);
            snap.waiting[0] = '\0';
            set_state(State::FOLLOWING, "following the setpoint stream");
          } else {
            fmt(snap.waiting, sizeof snap.waiting, "stream is %.4f rad from the actual position; holding", off);
          }
        } else if (check_continuity(nw, t_bus, err, sizeof err)) {
          adopt(sync_ns);
        } else {
          refuse(err, nw.tag);
        }
      } else {
        refuse("out of order: stamp not newer than the window in force", nw.tag);
      }
    }
    for (AxisSnapshot& a : snap.axes) a.controlword = CW_ENABLE_OPERATION;
    if (snap.state != State::FOLLOWING || !has_window) return;
    double p[N_AXES], v[N_AXES];
    const bool inside = window->sample(t_bus, p, v);
    const double age = t_bus - window->stamp();
    ++snap.age_hist[hist_bin(age, AGE_HIST_BIN_S, AGE_HIST_BINS)];
    if (inside) {
      for (int j = 0; j < N_AXES; ++j) snap.axes[j].target = p[j], commanded_velocity[j] = v[j];
    } else if (std::max(std::fabs(commanded_velocity[0]), std::fabs(commanded_velocity[1])) > MOVING_RAD_S) {
      const double gap = t_bus - window->end();
      if (gap <= cfg.starve_grace_s) {
        // A late message: carry on at the last velocity for a few periods; the next window
        // must then join up (continuity).
        ++snap.starved_periods;
        for (int j = 0; j < N_AXES; ++j) snap.axes[j].target += commanded_velocity[j] * cfg.period_s;
      } else {
        // Holding the last target would stop the cranks with no ramp; the drives' quick stop ramps.
        fmt(err, sizeof err, "setpoint stream starved while moving: the look-ahead ended %.4f s ago (grace %s s)",
            gap, pyf(cfg.starve_grace_s).s);
        enter_fault(err);
      }
    }
  }

  // ---- the period ----
  void period_stats(int64_t now, int64_t sync_ns) {
    const int64_t period_ns = to_ns(cfg.period_s);
    const int64_t late = now - sync_ns;
    ++snap.period_hist[hist_bin(static_cast<double>(late) * 1e-9, PERIOD_HIST_BIN_S, PERIOD_HIST_BINS)];
    if (late > period_ns / 4) ++snap.late_syncs;
    if (last_sync_ns >= 0 && period_ns > 0) {
      const int64_t gap = sync_ns - last_sync_ns;
      if (2 * gap > 3 * period_ns)
        snap.missed_syncs += static_cast<uint64_t>(round_even(static_cast<double>(gap) / period_ns)) - 1;
    }
    last_sync_ns = sync_ns;
  }

  void cycle(int64_t now, int64_t sync_ns) {
    const double t_bus = stamp_time(sync_ns);
    if (walking() || snap.state == State::INIT) {
      for (AxisSnapshot& a : snap.axes) a.target = a.position;
    } else if (faulted()) {
      if (quick_stop)
        for (AxisSnapshot& a : snap.axes) a.controlword = CW_QUICK_STOP, a.target = a.position;  // no jump after
    } else {
      follow(sync_ns, t_bus);
    }
    for (int i = 0; i < N_AXES; ++i) {
      const AxisSnapshot& a = snap.axes[i];
      const int32_t c = to_counts(cfg.axes[i], a.target);
      uint32_t u;
      std::memcpy(&u, &c, 4);
      const uint8_t d[6] = {static_cast<uint8_t>(a.controlword & 0xFF), static_cast<uint8_t>(a.controlword >> 8),
                            static_cast<uint8_t>(u), static_cast<uint8_t>(u >> 8), static_cast<uint8_t>(u >> 16),
                            static_cast<uint8_t>(u >> 24)};
      if (!send(now, COB_RPDO1 + static_cast<uint32_t>(cfg.axes[i].node_id), d, 6)) return;
    }
    counter = static_cast<uint8_t>(counter % SYNC_OVERFLOW + 1);
    if (!send(now, COB_SYNC, &counter, 1)) return;
    ++snap.syncs;
    last_sync_stamp = t_bus;
    if (phase == Phase::CLOSE_DISABLE && --disable_left <= 0) {
      snap.cyclic = false;
      complete(true, snap.reason);
    }
  }

  void heartbeat(int64_t now) {
    if (cfg.master_heartbeat_s <= 0) return;
    if (last_hb_ns >= 0 && now - last_hb_ns < to_ns(cfg.master_heartbeat_s)) return;
    last_hb_ns = now;
    const uint8_t nmt = snap.cyclic ? 5 : 127;
    send(now, COB_HEARTBEAT + static_cast<uint32_t>(cfg.master_node_id), &nmt, 1);
  }

  void publish(int64_t now) {
    snap.t_ns = now;
    for (AxisSnapshot& a : snap.axes) a.following_error = a.target - a.position;
    if (pub_mu.try_lock()) {
      pub = snap;
      pub_refusal_clock = refusal_clock_loop;
      std::copy(std::begin(results), std::end(results), std::begin(pub_results));
      pub_mu.unlock();
    }  // else a reader holds it: published next period
    if (event_due) {
      const uint64_t one = 1;
      if (::write(efd, &one, sizeof one) < 0) { /* full counter: already readable */ }
      event_due = false;
    }
  }
};

Core::Core(Bus& bus, const Config& cfg) : impl_(new Impl(bus, cfg)) {
  impl_->efd = ::eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
  impl_->publish(0);
}

Core::~Core() {
  if (impl_->efd >= 0) ::close(impl_->efd);
  delete impl_;
}

bool Core::submit_window(const double* t, const double* pos, const double* vel, const double* acc, int n,
                         uint64_t tag, std::string* why) {
  Impl& m = *impl_;
  std::lock_guard<std::mutex> g(m.py_mu);
  std::string r;
  if (n > MAX_WINDOW_POINTS) {
    r = "too many points: " + std::to_string(n) + " (at most " + std::to_string(MAX_WINDOW_POINTS) + ")";
  } else {
    const char* names[N_AXES] = {m.cfg_py.axes[0].name, m.cfg_py.axes[1].name};
    r = check_window(t, pos, vel, acc, n, m.cfg_py.limits, names);
  }
  if (!r.empty()) {
    ++m.py_refused;
    m.py_refused_tag = tag;
    fmt(m.py_last_refusal, sizeof m.py_last_refusal, "%s", r.c_str());
    m.py_refusal_clock = m.refusal_clock.fetch_add(1) + 1;
    if (why) *why = r;
    return false;
  }
  {
    std::lock_guard<std::mutex> w(m.win_mu);
    const size_t k = static_cast<size_t>(n);
    m.inbox.n = n;
    m.inbox.tag = tag;
    std::memcpy(m.inbox.t, t, k * sizeof(double));
    std::memcpy(m.inbox.pos, pos, k * N_AXES * sizeof(double));
    std::memcpy(m.inbox.vel, vel, k * N_AXES * sizeof(double));
    std::memcpy(m.inbox.acc, acc, k * N_AXES * sizeof(double));
    m.inbox.gen = m.submit_gen.load(std::memory_order_relaxed) + 1;
    m.submit_gen.store(m.inbox.gen, std::memory_order_release);
  }
  if (why) why->clear();
  return true;
}

void Core::configure(const Config& cfg) {
  std::lock_guard<std::mutex> g(impl_->py_mu);
  impl_->cfg_py = cfg;
  std::lock_guard<std::mutex> c(impl_->cfg_mu);
  impl_->cfg_in = cfg;
  impl_->cfg_new.store(true, std::memory_order_release);
}

uint64_t Core::command(Command c, const char* text) {
  std::lock_guard<std::mutex> g(impl_->py_mu);
  CmdMsg m;
  m.c = c;
  m.seq = impl_->cmd_issued + 1;
  fmt(m.text, sizeof m.text, "%s", text ? text : "");
  if (!impl_->cmds.push(m)) return 0;
  return ++impl_->cmd_issued;
}

bool Core::send_frame(const Frame& f) {
  std::lock_guard<std::mutex> g(impl_->tx_mu);
  return impl_->tx.push(f);
}

bool Core::recv_frame(Frame& f) {
  std::lock_guard<std::mutex> g(impl_->rx_mu);
  return impl_->rx.pop(f);
}

bool Core::pop_log(Frame& f) {
  std::lock_guard<std::mutex> g(impl_->log_mu);
  return impl_->log.pop(f);
}

void Core::snapshot(Snapshot& out) const {
  Impl& m = *impl_;
  uint64_t loop_clock;
  {
    std::lock_guard<std::mutex> g(m.pub_mu);
    out = m.pub;
    loop_clock = m.pub_refusal_clock;
  }
  std::lock_guard<std::mutex> g(m.py_mu);  // refusals counted on this side, merged in
  out.refused += m.py_refused;
  if (m.py_refusal_clock > loop_clock) {
    fmt(out.last_refusal, sizeof out.last_refusal, "%s", m.py_last_refusal);
    out.refused_tag = m.py_refused_tag;
  }
}

bool Core::command_result(uint64_t seq, bool& ok, std::string& text) const {
  Impl& m = *impl_;
  std::lock_guard<std::mutex> g(m.pub_mu);
  if (m.pub.command_seq < seq) return false;
  const CmdResult& r = m.pub_results[seq % N_RESULTS];
  if (r.seq == seq) {
    ok = r.ok;
    text = r.text;
  } else {
    ok = m.pub.command_ok;
    text = m.pub.command_text;
  }
  return true;
}

int Core::event_fd() const { return impl_->efd; }

void Core::step(int64_t now_ns, int64_t sync_ns) {
  Impl& m = *impl_;
  m.period_stats(now_ns, sync_ns);
  m.bus.advance(now_ns);
  m.receive(now_ns);
  m.send_queued(now_ns);
  m.take_config();
  m.take_commands(now_ns);
  m.run_phase(now_ns);
  m.check_faults(now_ns);
  if (m.snap.cyclic) m.cycle(now_ns, sync_ns);
  m.heartbeat(now_ns);
  m.publish(now_ns);
}

void Core::flush(int64_t now_ns) {
  Impl& m = *impl_;
  m.send_queued(now_ns);
  m.bus.advance(now_ns);
  m.receive(now_ns);
  m.publish(now_ns);
}

}  // namespace fivebar
