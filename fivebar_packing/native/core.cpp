// The core's period: read, update, write (core_impl.hpp names the files of each part).
#include <sys/eventfd.h>
#include <unistd.h>

#include "core_impl.hpp"

namespace fivebar {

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

Core::Core(Bus& bus, const Config& cfg) : impl_(new Impl(bus, cfg)) {
  impl_->mail.efd = ::eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
  impl_->publish(0);
}

Core::~Core() {
  impl_->canlog.close();  // its thread drains the log ring: ended first
  if (impl_->mail.efd >= 0) ::close(impl_->mail.efd);
  delete impl_;
}

void Core::step(int64_t now_ns, int64_t sync_ns) {
  Impl& m = *impl_;
  m.read(now_ns, sync_ns);
  m.update(now_ns, sync_ns);
  m.write(now_ns, sync_ns);
}

void Core::flush(int64_t now_ns) {
  Impl& m = *impl_;
  m.send_queued(now_ns);
  m.bus.advance(now_ns);
  m.receive(now_ns);
  m.publish(now_ns);
}

int64_t Core::period_ns() const { return to_ns(impl_->cfg.period_s); }

// Read: the period's lateness, the bus's time, every frame received, Python's frames sent, the
// newest settings and the commands waiting.
void Core::Impl::read(int64_t now, int64_t sync_ns) {
  period_stats(now, sync_ns);
  bus.advance(now);
  receive(now);
  send_queued(now);
  take_config();
  take_commands(now);
}

// Update: a period of the walk (or close), the fault checks, and the targets at the SYNC instant.
void Core::Impl::update(int64_t now, int64_t sync_ns) {
  run_phase(now);
  check_faults(now);
  if (snap.cyclic) targets(sync_ns);
}

// Write: both RPDOs and the SYNC, the master heartbeat when due, the snapshot.
void Core::Impl::write(int64_t now, int64_t sync_ns) {
  if (snap.cyclic) send_cycle(now, sync_ns);
  heartbeat(now);
  publish(now);
}

void Core::Impl::take_config() {
  if (!mail.cfg_new.load(std::memory_order_acquire) || !mail.cfg_mu.try_lock()) return;
  cfg = mail.cfg_in;
  mail.cfg_new.store(false, std::memory_order_relaxed);
  mail.cfg_mu.unlock();
}

}  // namespace fivebar
