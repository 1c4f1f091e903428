// Simulated CiA 402 CSP drives on an in-process bus: the bus the core runs on in simulation and
// in tests. Each drive serves NMT (boot-up, heartbeat producer), expedited SDO over an object
// dictionary built from the EDS (Python reads config/hybrid_servo.eds with canopen and passes the
// entries), runs the CiA 402 state machine, follows its RPDO target in CSP through a first-order
// lag at each SYNC and answers with its TPDOs (mapping read from 0x1A00.. at NMT start). Quick
// stop and the fault reaction ramp down at 0x6085; a following error beyond 0x6065 for 0x6066 ms
// faults the drive (EMCY 0x8611); the heartbeat consumer (0x1016) losing the master's heartbeat
// acts per 0x6007 (3: quick stop) with EMCY 0x8130.
//
// With a load model (SimLoadConfig, drives/sim_load.py) the bus couples two drives through the
// linkage's dynamics, tau = M(q) qdd + h(q, qd) + G(q) from a periodic table over both crank
// angles: at each SYNC, where the acceleration a following drive's lag asks for needs more torque
// than the peak curve gives at its speed, the torque is held at the curve and the accelerations
// follow from the dynamics. Without one the drives follow their lag alone, as before.
//
// Threads: advance/recv/send are called by the core's thread. The injections and the read-outs
// are called from Python threads: they are atomics, taken at the next advance or frame.
#pragma once

#include <atomic>
#include <cstdint>
#include <deque>
#include <memory>
#include <string>
#include <vector>

#include "frame.hpp"

namespace fivebar {

struct OdEntry {
  uint16_t index = 0;
  uint8_t subindex = 0;
  uint8_t size = 4;  // bytes: 1, 2 or 4 (8 for 64-bit types)
  bool is_signed = false;
  bool readable = true;
  bool writable = true;
  int64_t value = 0;  // the EDS default
};

struct SimDriveConfig {
  int node_id = 1;
  double lag_s = 0.004;       // first-order lag of the motor behind the CSP target
  int64_t initial_counts = 0;  // the motor's position at power-on, counts
  std::vector<OdEntry> od;
};

// The two cranks' load (drives/sim_load.py): entries per grid point in the order M11, M12, M22,
// c1 (w1^2, w1 w5, w5^2), c5 (the same), G1, G5; values[(e * n + i1) * n + i5] at theta1 = i1 h,
// theta5 = i5 h, h = 2 pi / n. Units rad, s, N m, kg m^2. n = 0: no load model.
struct SimLoadConfig {
  static constexpr int kEntries = 11;
  int node_id[2] = {0, 0};
  double counts_per_rad[2] = {1.0, 1.0};  // crank angle = (counts - zero_offset) / counts_per_rad
  int64_t zero_offset[2] = {0, 0};
  int n = 0;
  std::vector<double> values;
  std::vector<double> curve_speed;   // peak torque curve at the crank: rad/s, rising from 0 ...
  std::vector<double> curve_torque;  // ... N m; 0 beyond the last speed
};

class SimDrive;

class SimBus : public Bus {
 public:
  explicit SimBus(const std::vector<SimDriveConfig>& drives, const SimLoadConfig& load = SimLoadConfig{});
  ~SimBus() override;

  void advance(int64_t t_ns) override;  // heartbeats, heartbeat consumer, delayed TPDOs
  bool recv(Frame& f) override;          // frames the drives sent, in order
  bool send(const Frame& f) override;    // delivered to every drive at once; a SYNC runs their cycle
  const char* error() const override;

  // ---- injections (any thread) ----
  void inject_error_frame();                 // an error frame appears on the bus
  void fail_sends(int n, const std::string& why);  // the next n sends fail with `why`
  int drive_index(int node_id) const;        // -1 when there is no such drive
  SimDrive& drive(int i);
  int n_drives() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

class SimDrive {
 public:
  explicit SimDrive(const SimDriveConfig& cfg);
  ~SimDrive();

  // ---- called by SimBus on the core's thread ----
  void on_frame(const Frame& f, int64_t t_ns, std::vector<Frame>& out);  // out: frames it answers with
  void advance(int64_t t_ns, std::vector<Frame>& out);
  // The motion a SYNC at t_ns would make when following in CSP (counts, counts/s, counts/s^2 of
  // the lag's demand); false when the drive would not follow its target at that SYNC.
  bool csp_demand(int64_t t_ns, double& pos, double& vel, double& acc) const;
  // The acceleration (counts/s^2) of the next SYNC in place of the lag's: the torque limit.
  void impose_acceleration(double acc);
  void note_torque_use(double use);  // |torque| / peak curve the lag asked for (peak_torque_use)

  // ---- injections (any thread; act at the next frame or advance) ----
  void set_fault(bool on, bool emcy = true);  // raise (EMCY 0x1000 and fault bit; emcy=false: the bit alone) or clear
  void drop_heartbeat(bool on);
  void set_lag(double seconds);       // >= 1e-4
  void delay_tpdo(double seconds);    // TPDOs leave this long after the SYNC
  void silence_tpdo(bool on);
  void silence_sdo(bool on);         // the SDO server stops answering

  // ---- read-outs (any thread) ----
  int node_id() const;
  double position_counts() const;    // the motor's real position, unwrapped
  double velocity_counts() const;    // counts/s
  uint16_t statusword() const;
  int nmt_state() const;             // 0 boot-up, 4 stopped, 5 operational, 127 pre-operational
  uint64_t syncs() const;
  uint64_t torque_limited_syncs() const;  // SYNCs at which the load model held the torque at the curve
  double peak_torque_use() const;     // the largest |torque| / peak curve asked for while following

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace fivebar
