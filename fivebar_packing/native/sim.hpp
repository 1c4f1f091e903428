// Simulated CiA 402 CSP drives on an in-process bus: the bus the core runs on in simulation and
// in tests. Each drive serves NMT (boot-up, heartbeat producer), expedited SDO over an object
// dictionary built from the EDS (Python reads config/hybrid_servo.eds with canopen and passes the
// entries), runs the CiA 402 state machine, follows its RPDO target in CSP through a first-order
// lag at each SYNC and answers with its TPDOs (mapping read from 0x1A00.. at NMT start). Quick
// stop and the fault reaction ramp down at 0x6085; a following error beyond 0x6065 for 0x6066 ms
// faults the drive (EMCY 0x8611); the heartbeat consumer (0x1016) losing the master's heartbeat
// acts per 0x6007 (3: quick stop) with EMCY 0x8130.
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

class SimDrive;

class SimBus : public Bus {
 public:
  explicit SimBus(const std::vector<SimDriveConfig>& drives);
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

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace fivebar
