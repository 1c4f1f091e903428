#include "loop.hpp"

#include <pthread.h>
#include <sched.h>
#include <time.h>

#include <algorithm>
#include <cerrno>
#include <stdexcept>

namespace fivebar {

int64_t monotonic_ns() {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<int64_t>(ts.tv_sec) * 1000000000 + ts.tv_nsec;
}

bool set_realtime(int priority) {
  sched_param sp{};
  sp.sched_priority = priority;
  return pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp) == 0;
}

static void sleep_until(int64_t t_ns) {
  timespec ts{};
  ts.tv_sec = t_ns / 1000000000;
  ts.tv_nsec = t_ns % 1000000000;
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, nullptr) == EINTR) {
  }
}

Loop::Loop(Core& core, int priority) : core_(core), priority_(priority) {
  if (core.period_ns() <= 0) throw std::invalid_argument("the core's period_s must be positive");
}

Loop::~Loop() { stop(); }

void Loop::start() {
  if (running_.exchange(true)) return;
  thread_ = std::thread([this] { run(); });
}

void Loop::stop() {
  running_.store(false);
  if (thread_.joinable()) thread_.join();
}

void Loop::run() {
  // its own name in the OS (it would inherit its starter's): per-thread CPU figures tell it apart
  pthread_setname_np(pthread_self(), "motor-loop");
  realtime_.store(set_realtime(priority_));
  int64_t deadline = monotonic_ns();
  while (running_.load(std::memory_order_relaxed)) {
    const int64_t period = std::max<int64_t>(core_.period_ns(), 1);  // settings taken at a step may change it
    deadline += period;
    sleep_until(deadline);
    int64_t now = monotonic_ns();
    if (now - deadline >= period) deadline += (now - deadline) / period * period;  // keep the grid; the core counts the gap
    core_.step(now, deadline);
  }
}

std::vector<int64_t> measure_floor(double period_s, double seconds, int priority) {
  const int64_t period = static_cast<int64_t>(period_s * 1e9 + 0.5);
  const int64_t n = static_cast<int64_t>(seconds / period_s);
  std::vector<int64_t> late;
  late.reserve(static_cast<size_t>(n));
  std::thread t([&] {
    set_realtime(priority);
    int64_t deadline = monotonic_ns();
    for (int64_t k = 0; k < n; ++k) {
      deadline += period;
      sleep_until(deadline);
      const int64_t now = monotonic_ns();
      late.push_back(now - deadline);
      if (now - deadline >= period) deadline += (now - deadline) / period * period;
    }
  });
  t.join();
  return late;
}

}  // namespace fivebar
