// Simulated CiA 402 CSP drives (see sim.hpp): a port of the former Python simulated drive as
// frame-in/frame-out functions, on the device state machine of cia402.hpp. The bus they sit on is
// sim_bus.cpp.
#include "sim.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <initializer_list>
#include <utility>

#include "cia402.hpp"
#include "sim_od.hpp"

namespace fivebar {
namespace {

using sim_od::decode_le;
using sim_od::encode_le;
using sim_od::normalise;
using sim_od::Obj;
using sim_od::Od;

constexpr int64_t kInt32Span = int64_t{1} << 32;
constexpr uint16_t EMCY_GENERIC = 0x1000;
constexpr uint16_t EMCY_FOLLOWING_ERROR = 0x8611;
constexpr uint16_t EMCY_HEARTBEAT = 0x8130;
constexpr uint8_t NMT_START = 0x01, NMT_STOP = 0x02, NMT_PREOP = 0x80, NMT_RESET_NODE = 0x81,
                  NMT_RESET_COMM = 0x82;

constexpr uint32_t SDO_NO_OBJECT = 0x06020000, SDO_NO_SUBINDEX = 0x06090011, SDO_READ_ONLY = 0x06010002,
                   SDO_WRITE_ONLY = 0x06010001, SDO_LENGTH = 0x06070010, SDO_BAD_COMMAND = 0x05040001;

// Python's ((c + 2**31) % 2**32) - 2**31.
int64_t wrap32(int64_t c) {
  const uint32_t u = static_cast<uint32_t>(static_cast<uint64_t>(c));
  return u >= 0x80000000u ? static_cast<int64_t>(u) - kInt32Span : static_cast<int64_t>(u);
}

// Python's round() of a float: nearest, ties to even (the default rounding mode); clamped.
int64_t round_i(double x) {
  if (!std::isfinite(x)) return 0;
  constexpr double lim = 9.0e18;
  x = std::min(std::max(x, -lim), lim);
  return static_cast<int64_t>(std::nearbyint(x));
}

Frame make_frame(uint32_t id, int64_t t_ns, std::initializer_list<uint8_t> data) {
  Frame f;
  f.id = id;
  f.t_ns = t_ns;
  f.len = static_cast<uint8_t>(std::min<size_t>(data.size(), 8));
  size_t i = 0;
  for (uint8_t b : data) {
    if (i >= 8) break;
    f.data[i++] = b;
  }
  return f;
}

struct PdoEntry {
  uint16_t index = 0;
  uint8_t sub = 0;
  uint8_t size = 0;
  bool is_signed = false;
};

struct Pdo {
  uint32_t cob = 0;
  int n = 0;
  int bytes = 0;
  PdoEntry e[8];
};

struct FaultCmd {
  bool on = false;
  bool emcy = true;
};

}  // namespace

// =================================================================================================
struct SimDrive::Impl {
  int node_id = 1;
  int64_t initial_counts = 0;
  Od od;
  DeviceStateMachine sm;  // cia402.hpp

  // the motor
  double pos = 0.0, vel = 0.0, ferr = 0.0;
  bool has_target = false;
  int64_t target = 0;
  bool ferr_active = false;
  double ferr_since = 0.0;
  double t = 0.0;  // simulated time, s (advanced by the SYNC slots that passed)
  int64_t anchor_ns = -1;  // the slot-0 time of the SYNC grid (its earliest arrival); -1: none yet
  int64_t sync_k = 0;      // the last SYNC's slot on that grid
  double goal0 = 0.0;         // the last SYNC's goal (counts), where the target's ramp starts
  bool have_goal0 = false;    // false: not following at the last SYNC (the goal steps)
  uint64_t n_syncs = 0;
  bool imposed = false;  // the bus's torque limit for the next SYNC (load model)
  double imposed_acc = 0.0;
  uint64_t n_limited = 0;
  double peak_use = 0.0;

  // configuration read at NMT start
  Pdo rpdo[2], tpdo[2];
  int n_rpdo = 0, n_tpdo = 0;
  double dt = 0.002, qs_dec = 0.0, ferr_window = 4294967296.0, ferr_timeout = 0.0;
  int mode_op = 0;
  int cons_node = 0;
  int64_t cons_time_ns = 0;
  int abort_option = 0;
  bool cons_heard = false;
  int64_t cons_last_ns = 0;

  // NMT and heartbeat producer
  int nmt = 0;
  int64_t hb_next_ns = -1;  // -1: not producing
  bool hb_dropped = false;  // as last taken from the injection

  std::vector<std::pair<int64_t, Frame>> delayed;  // TPDOs held back by delay_tpdo, in release order

  // injections
  MpscRing<FaultCmd, 64> faults;
  std::atomic<bool> inj_drop_hb{false}, inj_silent{false}, inj_sdo_silent{false};
  std::atomic<double> inj_lag{0.004}, inj_delay{0.0};

  // read-outs
  std::atomic<double> out_pos{0.0}, out_vel{0.0};
  std::atomic<uint16_t> out_sw{0};
  std::atomic<int> out_nmt{0};
  std::atomic<uint64_t> out_syncs{0};
  std::atomic<uint64_t> out_limited{0};
  std::atomic<double> out_use{0.0};

  uint16_t statusword() const {
    uint16_t sw = sm.statusword();
    if (ferr_active) sw |= SW_FOLLOWING_ERROR;
    return sw;
  }

  void publish() {
    out_pos.store(pos, std::memory_order_relaxed);
    out_vel.store(vel, std::memory_order_relaxed);
    out_sw.store(statusword(), std::memory_order_relaxed);
    out_nmt.store(nmt, std::memory_order_relaxed);
    out_syncs.store(n_syncs, std::memory_order_relaxed);
    out_limited.store(n_limited, std::memory_order_relaxed);
    out_use.store(peak_use, std::memory_order_relaxed);
  }

  void emcy(uint16_t code, uint8_t reg, int64_t t_ns, std::vector<Frame>& out) {
    out.push_back(make_frame(COB_EMCY + node_id, t_ns,
                             {static_cast<uint8_t>(code & 0xFF), static_cast<uint8_t>(code >> 8), reg, 0, 0, 0, 0, 0}));
  }

  void raise(uint16_t code, bool send_emcy, int64_t t_ns, std::vector<Frame>& out) {
    sm.fault();
    od.set(0x1001, 0, 0x01);
    od.set(0x603F, 0, code);
    if (send_emcy) emcy(code, 0x01, t_ns, out);
  }

  void take_injections(int64_t t_ns, std::vector<Frame>& out) {
    FaultCmd c;
    while (faults.pop(c)) {
      if (c.on) {
        raise(EMCY_GENERIC, c.emcy, t_ns, out);
      } else {
        sm.fault_active = false;
        ferr_active = false;
        od.set(0x1001, 0, 0);
        od.set(0x603F, 0, 0);
        emcy(0, 0, t_ns, out);  // EMCY reset
      }
    }
    const bool drop = inj_drop_hb.load(std::memory_order_relaxed);
    hb_dropped = drop;  // the producer's schedule runs on while dropped: it resumes on its grid
  }

  void schedule_heartbeat(int64_t from_ns) {
    const int64_t ms = od.get(0x1017, 0);
    hb_next_ns = (nmt != 0 && ms > 0) ? from_ns + ms * 1000000 : -1;
  }

  double period() {
    const Obj* v = od.find(0x60C2, 1);
    const Obj* i = od.find(0x60C2, 2);
    if (!v || !i) return 0.002;
    const double p = static_cast<double>(v->value) * std::pow(10.0, static_cast<double>(i->value));
    return (std::isfinite(p) && p > 0.0) ? p : 0.002;
  }

  int read_pdo_maps(uint16_t com_base, uint16_t map_base, Pdo* pdos) {
    int n = 0;
    for (uint16_t k = 0; k < 2; ++k) {
      const int64_t cob = od.get(static_cast<uint16_t>(com_base + k), 1, 0x80000000LL);
      if (cob & 0x80000000LL) continue;
      Pdo& p = pdos[n];
      p = Pdo{};
      p.cob = static_cast<uint32_t>(cob & 0x7FF);
      const int64_t count = std::min<int64_t>(od.get(static_cast<uint16_t>(map_base + k), 0), 8);
      for (int64_t j = 1; j <= count; ++j) {
        const uint32_t m = static_cast<uint32_t>(od.get(static_cast<uint16_t>(map_base + k), static_cast<uint8_t>(j)));
        const uint16_t index = static_cast<uint16_t>(m >> 16);
        const uint8_t sub = static_cast<uint8_t>((m >> 8) & 0xFF);
        const Obj* o = od.find(index, sub);
        if (!o) o = od.find(index, 0);  // a variable mapped with a subindex
        if (!o || p.bytes + o->e.size > 8) continue;
        p.e[p.n++] = PdoEntry{o->e.index, o->e.subindex, o->e.size, o->e.is_signed};
        p.bytes += o->e.size;
      }
      ++n;
    }
    return n;
  }

  void nmt_start() {
    nmt = 5;
    n_rpdo = read_pdo_maps(0x1400, 0x1600, rpdo);
    n_tpdo = read_pdo_maps(0x1800, 0x1A00, tpdo);
    dt = period();
    anchor_ns = -1;
    have_goal0 = false;
    mode_op = static_cast<int>(od.get(0x6060, 0));
    qs_dec = static_cast<double>(od.get(0x6085, 0));
    ferr_window = static_cast<double>(od.get(0x6065, 0, 4294967295LL));
    ferr_timeout = static_cast<double>(od.get(0x6066, 0)) * 1e-3;
    const uint32_t hb = static_cast<uint32_t>(od.get(0x1016, 1));
    cons_node = static_cast<int>((hb >> 16) & 0xFF);
    cons_time_ns = static_cast<int64_t>(hb & 0xFFFF) * 1000000;
    if (cons_node == 0) cons_time_ns = 0;
    cons_heard = false;
    abort_option = static_cast<int>(od.get(0x6007, 0));
  }

  void nmt_reset(uint8_t cmd, int64_t t_ns, std::vector<Frame>& out) {
    n_rpdo = n_tpdo = 0;
    cons_node = 0;
    cons_time_ns = 0;
    cons_heard = false;
    delayed.clear();
    if (cmd == NMT_RESET_NODE) {
      od.reset();
      sm = DeviceStateMachine{};
      sm.state = DriveState::SWITCH_ON_DISABLED;
      ferr_active = false;
      ferr = 0.0;
    }
    has_target = false;
    out.push_back(make_frame(COB_HEARTBEAT + node_id, t_ns, {0x00}));  // boot-up
    nmt = 127;
    schedule_heartbeat(t_ns);
  }

  // -- SDO server ------------------------------------------------------------------------------
  int64_t live_value(uint16_t index, int64_t stored) {
    switch (index) {
      case 0x6041: return statusword();
      case 0x6064: return wrap32(round_i(pos));
      case 0x606C: return round_i(vel);
      case 0x60F4: return round_i(ferr);
      case 0x6061: return od.get(0x6060, 0);
      default: return stored;
    }
  }

  void sdo_abort(const uint8_t* req, uint32_t code, int64_t t_ns, std::vector<Frame>& out) {
    out.push_back(make_frame(COB_SDO_TX + node_id, t_ns,
                             {0x80, req[1], req[2], req[3], static_cast<uint8_t>(code & 0xFF), static_cast<uint8_t>((code >> 8) & 0xFF),
                              static_cast<uint8_t>((code >> 16) & 0xFF), static_cast<uint8_t>(code >> 24)}));
  }

  void on_sdo(const Frame& f, int64_t t_ns, std::vector<Frame>& out) {
    if (f.len < 4) return;
    uint8_t req[8] = {};
    std::memcpy(req, f.data, std::min<size_t>(f.len, 8));
    const uint8_t cmd = req[0];
    const int ccs = cmd >> 5;
    const uint16_t index = static_cast<uint16_t>(req[1] | (req[2] << 8));
    const uint8_t sub = req[3];
    if (ccs == 4) return;  // the client aborts: no answer
    if (ccs != 1 && ccs != 2) return sdo_abort(req, SDO_BAD_COMMAND, t_ns, out);  // segments, blocks
    const bool expedited = cmd & 0x02;
    if (ccs == 1 && !expedited) return sdo_abort(req, SDO_BAD_COMMAND, t_ns, out);  // segmented download
    if (!od.has_index(index)) return sdo_abort(req, SDO_NO_OBJECT, t_ns, out);
    Obj* o = od.find(index, sub);
    if (!o) return sdo_abort(req, SDO_NO_SUBINDEX, t_ns, out);
    if (ccs == 1) {
      if (!o->e.writable) return sdo_abort(req, SDO_READ_ONLY, t_ns, out);
      const bool size_indicated = cmd & 0x01;
      const int n = size_indicated ? 4 - ((cmd >> 2) & 0x03) : o->e.size;
      if (n != o->e.size || f.len < 4 + n) return sdo_abort(req, SDO_LENGTH, t_ns, out);
      const int64_t value = normalise(decode_le(req + 4, n), o->e.size, o->e.is_signed);
      o->value = value;
      if (index == 0x6040) sm.controlword(static_cast<uint16_t>(value));
      if (index == 0x1017) schedule_heartbeat(t_ns);
      out.push_back(make_frame(COB_SDO_TX + node_id, t_ns, {0x60, req[1], req[2], req[3], 0, 0, 0, 0}));
      return;
    }
    if (!o->e.readable) return sdo_abort(req, SDO_WRITE_ONLY, t_ns, out);
    if (o->e.size > 4) return sdo_abort(req, SDO_BAD_COMMAND, t_ns, out);  // would need a segmented upload
    Frame a = make_frame(COB_SDO_TX + node_id, t_ns, {static_cast<uint8_t>(0x43 | ((4 - o->e.size) << 2)), req[1], req[2], req[3], 0, 0, 0, 0});
    encode_le(a.data + 4, o->e.size, live_value(index, o->value));
    out.push_back(a);
  }

  // -- PDOs and the cycle ------------------------------------------------------------------------
  void on_rpdo(const Pdo& p, const Frame& f) {
    if (f.len < p.bytes) return;  // too short: ignored
    int offset = 0;
    for (int i = 0; i < p.n; ++i) {
      const PdoEntry& e = p.e[i];
      const int64_t value = normalise(decode_le(f.data + offset, e.size), e.size, e.is_signed);
      offset += e.size;
      od.set(e.index, e.sub, value);
      if (e.index == 0x6040) {
        sm.controlword(static_cast<uint16_t>(value));
      } else if (e.index == 0x607A) {
        target = value;
        has_target = true;
      }
    }
  }

  int64_t pdo_value(const PdoEntry& e) {
    switch (e.index) {
      case 0x6041: return statusword();
      case 0x6064: return wrap32(round_i(pos));
      case 0x606C: return round_i(vel);
      case 0x60F4: return round_i(ferr);
      case 0x6061: return mode_op;
      default: return od.get(e.index, e.sub);
    }
  }

  void check_following_error(int64_t t_ns, std::vector<Frame>& out) {
    if (std::fabs(ferr) <= ferr_window) {
      ferr_active = false;
      return;
    }
    if (!ferr_active) {
      ferr_active = true;
      ferr_since = t;
    }
    if (t - ferr_since >= ferr_timeout) raise(EMCY_FOLLOWING_ERROR, true, t_ns, out);
  }

  bool follows_csp() const { return nmt == 5 && sm.follows_target() && mode_op == MODE_CSP && has_target; }

  double csp_goal() const { return pos + static_cast<double>(wrap32(target - round_i(pos))); }

  // The SYNC slot of a SYNC at t_ns. The core sends SYNC on a grid of periods, late by less than
  // a period or not at all (it skips a slot it missed), and samples the targets at the slot; so
  // the slots since the last SYNC, counted from the grid's earliest arrival, are the time the
  // targets moved on, whatever the jitter. -1: the first SYNC, or the first after SYNC was lost
  // (over 25 periods): a new grid.
  int64_t sync_slot(int64_t t_ns) const {
    const double period_ns = dt * 1e9;
    if (anchor_ns < 0 || !(period_ns > 0)) return -1;
    const int64_t k = static_cast<int64_t>(std::floor(static_cast<double>(t_ns - anchor_ns) / period_ns + 0.05));
    if (k - sync_k > 25) return -1;
    return std::max(k, sync_k + 1);
  }

  // The time the drive moves for at that SYNC: the slots since the last one (a skipped slot is a
  // target two periods on, over two periods); moving one period for it would read as a step of
  // the target and ask the load for a burst of torque that no real drive sees.
  double sync_dt(int64_t t_ns) const {
    const int64_t k = sync_slot(t_ns);
    return k < 0 ? dt : static_cast<double>(k - sync_k) * dt;
  }

  void take_slot(int64_t t_ns) {
    const int64_t k = sync_slot(t_ns);
    if (k < 0) {
      anchor_ns = t_ns, sync_k = 0;
      return;
    }
    sync_k = k;
    anchor_ns = std::min(anchor_ns, t_ns - static_cast<int64_t>(std::llround(static_cast<double>(k) * dt * 1e9)));
  }

  // The first-order lag's position and velocity after h seconds of the target moving linearly
  // from the last SYNC's goal to this one (a CSP drive's linear interpolation). On a steady ramp
  // it moves at the ramp's speed whatever h is, so a late SYNC asks no torque of its own.
  void lag_move(double goal, double h, double& p1, double& v1) const {
    const double r = have_goal0 ? (goal - goal0) / h : 0.0;
    const double lag = inj_lag.load(std::memory_order_relaxed);
    if (!(lag > 0)) {
      p1 = goal, v1 = r;
      return;
    }
    const double e = std::exp(-h / lag);
    const double dev = pos - (have_goal0 ? goal0 : goal) + r * lag;  // off the ramp's steady lag
    p1 = goal - r * lag + dev * e;
    v1 = r - dev * e / lag;
  }

  void on_sync(int64_t t_ns, std::vector<Frame>& out) {
    ++n_syncs;
    const double h = sync_dt(t_ns);
    take_slot(t_ns);
    t += h;
    const bool limited = imposed;
    imposed = false;
    if (sm.follows_target() && mode_op == MODE_CSP && has_target) {
      const double goal = csp_goal();
      if (limited) {  // the torque the lag asks for is past the curve: the load's acceleration
        vel += imposed_acc * h;
        pos += vel * h;
        ++n_limited;
      } else {
        double p1 = 0, v1 = 0;
        lag_move(goal, h, p1, v1);
        pos = p1, vel = v1;
      }
      goal0 = goal, have_goal0 = true;
      ferr = goal - pos;
      check_following_error(t_ns, out);
    } else if (sm.braking()) {
      have_goal0 = false;
      const double dec = qs_dec * h;
      vel = std::copysign(std::max(std::fabs(vel) - dec, 0.0), vel);
      pos += vel * h;
      ferr = 0.0;
      if (vel == 0.0) sm.fault_reaction_done();
    } else {
      have_goal0 = false;
      vel = 0.0;
      ferr = 0.0;
    }
    if (inj_silent.load(std::memory_order_relaxed)) return;
    const double delay = inj_delay.load(std::memory_order_relaxed);
    for (int k = 0; k < n_tpdo; ++k) {
      const Pdo& p = tpdo[k];
      Frame fr;
      fr.id = p.cob;
      fr.t_ns = t_ns;
      fr.len = static_cast<uint8_t>(p.bytes);
      int offset = 0;
      for (int i = 0; i < p.n; ++i) {
        encode_le(fr.data + offset, p.e[i].size, pdo_value(p.e[i]));
        offset += p.e[i].size;
      }
      if (delay > 0.0) {
        delayed.emplace_back(t_ns + static_cast<int64_t>(std::llround(delay * 1e9)), fr);
      } else {
        out.push_back(fr);
      }
    }
  }

  void comm_error(int64_t t_ns, std::vector<Frame>& out) {
    switch (abort_option) {
      case 1:
        raise(EMCY_HEARTBEAT, true, t_ns, out);
        return;
      case 2:
        if (sm.state != DriveState::FAULT && sm.state != DriveState::FAULT_REACTION_ACTIVE &&
            sm.state != DriveState::NOT_READY_TO_SWITCH_ON)
          sm.state = DriveState::SWITCH_ON_DISABLED;
        break;
      case 3:
        if (sm.state == DriveState::OPERATION_ENABLED) sm.state = DriveState::QUICK_STOP_ACTIVE;
        break;
      default:
        break;
    }
    emcy(EMCY_HEARTBEAT, 0x10, t_ns, out);  // communication error (error register bit 4)
  }

  void on_frame(const Frame& f, int64_t t_ns, std::vector<Frame>& out) {
    take_injections(t_ns, out);
    if (!(f.flags & (FLAG_ERROR | FLAG_RTR | FLAG_EXTENDED))) {
      const uint32_t id = f.id;
      if (id == COB_NMT) {
        if (f.len >= 2 && (f.data[1] == 0 || f.data[1] == node_id)) {
          const uint8_t cmd = f.data[0];
          if (cmd == NMT_RESET_NODE || cmd == NMT_RESET_COMM) nmt_reset(cmd, t_ns, out);
          else if (cmd == NMT_START) nmt_start();
          else if (cmd == NMT_STOP) nmt = 4;
          else if (cmd == NMT_PREOP) nmt = 127;
        }
      } else if (id == COB_SYNC) {
        if (nmt == 5) on_sync(t_ns, out);
      } else if (id == COB_SDO_RX + static_cast<uint32_t>(node_id)) {
        if (nmt != 4 && !inj_sdo_silent.load(std::memory_order_relaxed)) on_sdo(f, t_ns, out);
      } else if (cons_time_ns > 0 && id == COB_HEARTBEAT + static_cast<uint32_t>(cons_node)) {
        cons_heard = true;
        cons_last_ns = t_ns;
      } else if (nmt == 5) {
        for (int k = 0; k < n_rpdo; ++k)
          if (rpdo[k].cob == id) on_rpdo(rpdo[k], f);
      }
    }
    publish();
  }

  void advance(int64_t t_ns, std::vector<Frame>& out) {
    take_injections(t_ns, out);
    if (hb_next_ns >= 0 && t_ns >= hb_next_ns) {
      if (!hb_dropped && nmt != 0) out.push_back(make_frame(COB_HEARTBEAT + node_id, t_ns, {static_cast<uint8_t>(nmt)}));
      const int64_t period = od.get(0x1017, 0) * 1000000;
      if (period <= 0) {
        hb_next_ns = -1;
      } else {
        while (hb_next_ns <= t_ns) hb_next_ns += period;  // one per advance: a late advance sends no burst
      }
    }
    if (cons_time_ns > 0 && cons_heard && t_ns - cons_last_ns > cons_time_ns) {
      cons_heard = false;  // armed again by the next heartbeat
      comm_error(t_ns, out);
    }
    if (!delayed.empty()) {
      size_t k = 0;
      while (k < delayed.size() && delayed[k].first <= t_ns) {
        Frame fr = delayed[k].second;
        fr.t_ns = t_ns;
        out.push_back(fr);
        ++k;
      }
      if (k) delayed.erase(delayed.begin(), delayed.begin() + static_cast<std::ptrdiff_t>(k));
    }
    publish();
  }
};

SimDrive::SimDrive(const SimDriveConfig& cfg) : impl_(new Impl) {
  Impl& d = *impl_;
  d.node_id = cfg.node_id;
  d.initial_counts = cfg.initial_counts;
  d.pos = static_cast<double>(cfg.initial_counts);
  d.inj_lag.store(std::max(1e-4, cfg.lag_s));
  d.od.load(cfg.od, cfg.node_id);
  d.delayed.reserve(64);
  d.publish();
}

SimDrive::~SimDrive() = default;

void SimDrive::on_frame(const Frame& f, int64_t t_ns, std::vector<Frame>& out) { impl_->on_frame(f, t_ns, out); }
void SimDrive::advance(int64_t t_ns, std::vector<Frame>& out) { impl_->advance(t_ns, out); }

bool SimDrive::csp_demand(int64_t t_ns, double& pos, double& vel, double& acc) const {
  const Impl& d = *impl_;
  if (!d.follows_csp()) return false;
  const double h = d.sync_dt(t_ns);
  double p1 = 0, v1 = 0;
  d.lag_move(d.csp_goal(), h, p1, v1);
  pos = d.pos;
  vel = d.vel;
  acc = (v1 - d.vel) / h;
  return true;
}

void SimDrive::impose_acceleration(double acc) {
  impl_->imposed = std::isfinite(acc);
  impl_->imposed_acc = acc;
}

void SimDrive::note_torque_use(double use) {
  if (std::isfinite(use)) impl_->peak_use = std::max(impl_->peak_use, use);
}

void SimDrive::set_fault(bool on, bool emcy) { impl_->faults.push(FaultCmd{on, emcy}); }
void SimDrive::drop_heartbeat(bool on) { impl_->inj_drop_hb.store(on); }
void SimDrive::set_lag(double seconds) { impl_->inj_lag.store(std::isfinite(seconds) ? std::max(1e-4, seconds) : 1e-4); }
void SimDrive::delay_tpdo(double seconds) { impl_->inj_delay.store(std::isfinite(seconds) ? std::max(0.0, seconds) : 0.0); }
void SimDrive::silence_tpdo(bool on) { impl_->inj_silent.store(on); }
void SimDrive::silence_sdo(bool on) { impl_->inj_sdo_silent.store(on); }

int SimDrive::node_id() const { return impl_->node_id; }
double SimDrive::position_counts() const { return impl_->out_pos.load(std::memory_order_relaxed); }
double SimDrive::velocity_counts() const { return impl_->out_vel.load(std::memory_order_relaxed); }
uint16_t SimDrive::statusword() const { return impl_->out_sw.load(std::memory_order_relaxed); }
int SimDrive::nmt_state() const { return impl_->out_nmt.load(std::memory_order_relaxed); }
uint64_t SimDrive::syncs() const { return impl_->out_syncs.load(std::memory_order_relaxed); }
uint64_t SimDrive::torque_limited_syncs() const { return impl_->out_limited.load(std::memory_order_relaxed); }
double SimDrive::peak_torque_use() const { return impl_->out_use.load(std::memory_order_relaxed); }

}  // namespace fivebar
