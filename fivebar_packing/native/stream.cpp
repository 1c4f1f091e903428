#include "stream.hpp"

#include <pthread.h>

#include <chrono>
#include <climits>
#include <stdexcept>

#include "loop.hpp"

namespace fivebar {

std::string StreamQueue::submit(const std::vector<int64_t>& deadlines, const uint8_t* rows, size_t row_size,
                                std::vector<StreamExtra> extras) {
  const size_t k = deadlines.size();
  if (k == 0) return "no rows";
  if (row_size == 0) return "empty rows";
  for (size_t i = 0; i < k; ++i) {
    const int64_t before = i ? deadlines[i - 1] : last_deadline_;
    if (deadlines[i] <= before) return "deadlines must rise, after every queued one";
  }
  int last_row = -1;
  for (const StreamExtra& e : extras) {
    if (e.row < last_row || e.row < 0 || static_cast<size_t>(e.row) >= k) return "extras must be by row, in order";
    if (e.data.empty()) return "an empty extra";
    last_row = e.row;
  }
  Batch b;
  b.deadlines = deadlines;
  b.rows.assign(rows, rows + k * row_size);
  b.row_size = row_size;
  b.extras = std::move(extras);
  batches_.push_back(std::move(b));
  last_deadline_ = deadlines.back();
  return "";
}

int StreamQueue::take_due(int64_t now_ns, std::vector<Out>& out) {
  std::vector<uint8_t> newest;
  size_t newest_at = out.size();  // the newest row goes before its own period's extras
  int due = 0;
  while (!batches_.empty()) {
    Batch& b = batches_.front();
    while (b.next < b.deadlines.size() && b.deadlines[b.next] <= now_ns) {
      ++due;
      const uint8_t* row = b.rows.data() + b.next * b.row_size;
      newest.assign(row, row + b.row_size);
      newest_at = out.size();
      while (b.next_extra < b.extras.size() && static_cast<size_t>(b.extras[b.next_extra].row) == b.next) {
        StreamExtra& e = b.extras[b.next_extra++];
        out.push_back({e.publisher, std::move(e.data)});
      }
      ++b.next;
    }
    if (b.next < b.deadlines.size()) break;
    batches_.pop_front();
  }
  if (due > 0) out.insert(out.begin() + static_cast<std::ptrdiff_t>(newest_at), Out{0, std::move(newest)});
  return due > 0 ? due - 1 : 0;
}

int64_t StreamQueue::next_deadline() const {
  for (const Batch& b : batches_)
    if (b.next < b.deadlines.size()) return b.deadlines[b.next];
  return INT64_MAX;
}

size_t StreamQueue::queued() const {
  size_t n = 0;
  for (const Batch& b : batches_) n += b.deadlines.size() - b.next;
  return n;
}

void StreamQueue::clear() {
  batches_.clear();
  last_deadline_ = 0;
}

SetpointStream::SetpointStream(std::vector<uintptr_t> publishers, int priority)
    : publishers_(std::move(publishers)), priority_(priority) {
  if (publishers_.empty()) throw std::invalid_argument("no publishers");
  for (uintptr_t p : publishers_)
    if (p == 0) throw std::invalid_argument("a publisher at address 0");
  void* rcl = loaded_library("librcl.so");
  if (rcl == nullptr) throw std::runtime_error("librcl.so is not loaded in this process (import rclpy first)");
  publish_ = reinterpret_cast<RclPublishFn>(dlsym(rcl, "rcl_publish_serialized_message"));
  if (publish_ == nullptr) throw std::runtime_error("librcl.so has no rcl_publish_serialized_message");
  if (void* rcutils = loaded_library("librcutils.so"))
    reset_error_ = reinterpret_cast<void (*)()>(dlsym(rcutils, "rcutils_reset_error"));
}

SetpointStream::~SetpointStream() { stop(); }

std::string SetpointStream::submit(const std::vector<int64_t>& deadlines, const uint8_t* rows, size_t row_size,
                                   std::vector<StreamExtra> extras) {
  for (const StreamExtra& e : extras)
    if (e.publisher < 0 || static_cast<size_t>(e.publisher) >= publishers_.size()) return "no such publisher";
  std::string why;
  {
    std::lock_guard<std::mutex> lk(mu_);
    why = queue_.submit(deadlines, rows, row_size, std::move(extras));
  }
  if (why.empty()) cv_.notify_one();
  return why;
}

void SetpointStream::start() {
  if (running_.exchange(true)) return;
  thread_ = std::thread([this] { run(); });
}

void SetpointStream::stop() {
  {
    std::lock_guard<std::mutex> lk(mu_);
    running_.store(false);
  }
  cv_.notify_one();
  if (thread_.joinable()) thread_.join();
}

int64_t SetpointStream::queued_until() const {
  std::lock_guard<std::mutex> lk(mu_);
  return queue_.queued_until();
}

StreamCounters SetpointStream::counters() const {
  std::lock_guard<std::mutex> lk(mu_);
  return counters_;
}

void SetpointStream::run() {
  pthread_setname_np(pthread_self(), "setpoint-stream");
  realtime_.store(set_realtime(priority_));
  std::vector<StreamQueue::Out> out;
  std::unique_lock<std::mutex> lk(mu_);
  while (running_.load()) {
    const int64_t next = queue_.next_deadline();
    if (next == INT64_MAX) {
      if (held_rows_) ++counters_.starved;
      held_rows_ = false;
      cv_.wait(lk, [this] { return !running_.load() || queue_.next_deadline() != INT64_MAX; });
      continue;
    }
    // libstdc++ waits on CLOCK_MONOTONIC for steady_clock, the clock of the deadlines
    const std::chrono::steady_clock::time_point at{std::chrono::nanoseconds(next)};
    if (cv_.wait_until(lk, at, [this] { return !running_.load(); })) break;
    out.clear();
    const int skipped = queue_.take_due(monotonic_ns(), out);
    held_rows_ = true;
    lk.unlock();
    uint64_t published = 0, extras = 0, failed = 0;
    int last_error = 0;
    for (StreamQueue::Out& o : out) {
      SerializedMessage msg{o.data.data(), o.data.size(), o.data.size(), {}};
      const int ret = publish_(reinterpret_cast<const void*>(publishers_[static_cast<size_t>(o.publisher)]), &msg,
                               nullptr);
      if (ret != 0) {
        ++failed;
        last_error = ret;
        if (reset_error_ != nullptr) reset_error_();
      } else if (o.publisher == 0) {
        ++published;
      } else {
        ++extras;
      }
    }
    lk.lock();
    counters_.published += published;
    counters_.extras += extras;
    counters_.failed += failed;
    counters_.skipped += static_cast<uint64_t>(skipped);
    if (failed) counters_.last_error = last_error;
  }
}

}  // namespace fivebar
