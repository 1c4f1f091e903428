#include "feedback.hpp"

#include <pthread.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <stdexcept>

#include "cdr.hpp"
#include "loop.hpp"

namespace fivebar {

uint64_t stream_number(const uint8_t* s, size_t n) {
  uint64_t h = 0xcbf29ce484222325ULL;
  for (size_t i = 0; i < n; ++i) {
    h ^= s[i];
    h *= 0x100000001b3ULL;
  }
  return h ? h : 1;
}

bool peek_frame_id(const uint8_t* raw, size_t len, std::string& out) {
  if (len < 16 || raw[0] != 0 || raw[1] != 1) return false;
  uint32_t n;
  std::memcpy(&n, raw + 12, 4);  // the string's length, its NUL counted
  if (n < 1 || n > len - 16) return false;
  out.assign(reinterpret_cast<const char*>(raw + 16), n - 1);
  return true;
}

// ---- the take rule ---------------------------------------------------------------------------
SetpointTake::SetpointTake(const std::array<std::string, N_AXES>& names) : name_store_(names) {
  for (int k = 0; k < N_AXES; ++k) names_[k] = name_store_[static_cast<size_t>(k)].c_str();
}

uint64_t SetpointTake::identify(const std::vector<uint8_t>& raw) {
  std::string frame_id;
  if (!peek_frame_id(raw.data(), raw.size(), frame_id)) frame_id.clear();
  const uint64_t key = stream_number(reinterpret_cast<const uint8_t*>(frame_id.data()), frame_id.size());
  for (const StreamSeen& s : streams_)
    if (s.number == key) return key;
  streams_.push_back({key, frame_id, 0});
  if (streams_.size() > STREAMS_KEPT) streams_.erase(streams_.begin());
  return key;
}

void SetpointTake::follow(uint64_t stream) {
  followed_ = stream;
  if (stream) last_followed_ = stream;
}

void SetpointTake::refuse(TakeRefusal r) {
  refusals_.push_back(std::move(r));
  while (refusals_.size() > REFUSALS_KEPT) {
    refusals_.pop_front();
    ++counters_.refusals_dropped;
  }
}

std::vector<TakeRefusal> SetpointTake::pop_refusals() {
  std::vector<TakeRefusal> out(std::make_move_iterator(refusals_.begin()), std::make_move_iterator(refusals_.end()));
  refusals_.clear();
  return out;
}

void SetpointTake::submit(uint64_t stream, const std::vector<uint8_t>& raw, Core& core, double period_s) {
  CdrWindow w;
  if (!window_from_cdr(raw.data(), raw.size(), names_, w)) {
    ++counters_.unreadable;
    refuse({stream, "", false, raw});
    return;
  }
  if (stream == followed_ || !followed_)
    take_interval_ = std::min(MAX_TAKE_INTERVAL_S, std::max(period_s, (w.t.back() - w.t.front()) / 4));
  std::string why;
  ++counters_.submitted;
  if (!core.submit_window(w.t.data(), w.pos.data(), w.vel.data(), w.acc.data(), w.n, counters_.taken, stream, &why)) {
    const bool other = followed_ && stream != followed_;
    if (other)
      for (StreamSeen& s : streams_)
        if (s.number == stream) ++s.refused;
    refuse({stream, why, other, {}});
  }
}

void SetpointTake::take(const std::vector<std::vector<uint8_t>>& messages, Core& core, double period_s,
                        const Snapshot& now) {
  if (messages.empty()) return;
  follow(now.state == State::FOLLOWING ? now.following_stream : 0);
  // the newest message of each stream, streams in the order first seen in this take
  std::vector<std::pair<uint64_t, size_t>> newest;
  uint64_t last = 0;
  for (size_t i = 0; i < messages.size(); ++i) {
    ++counters_.taken;
    last = identify(messages[i]);
    auto it = std::find_if(newest.begin(), newest.end(), [last](const auto& kv) { return kv.first == last; });
    if (it == newest.end())
      newest.emplace_back(last, i);
    else
      it->second = i;
  }
  if (followed_) {
    std::stable_partition(newest.begin(), newest.end(), [this](const auto& kv) { return kv.first == followed_; });
    for (const auto& [stream, i] : newest) submit(stream, messages[i], core, period_s);
    return;
  }
  const bool has_last_followed = std::any_of(newest.begin(), newest.end(),
                                             [this](const auto& kv) { return kv.first == last_followed_; });
  const uint64_t pick = has_last_followed ? last_followed_ : last;
  for (const auto& [stream, i] : newest)
    if (stream == pick) submit(stream, messages[i], core, period_s);
}

// ---- joint_states ----------------------------------------------------------------------------
JointStateFeed::JointStateFeed(std::vector<uint8_t> tmpl, size_t pos_at, size_t vel_at)
    : tmpl_(std::move(tmpl)), pos_at_(pos_at), vel_at_(vel_at) {
  const size_t need = 8 * N_AXES;
  if (tmpl_.size() < 12 || pos_at_ < 12 || vel_at_ < 12 || pos_at_ > tmpl_.size() - need ||
      vel_at_ > tmpl_.size() - need)
    throw std::invalid_argument("the joint_states template does not hold the stamp and both joints' doubles");
}

std::optional<std::vector<uint8_t>> JointStateFeed::next(const Snapshot& snap) {
  double t = 0.0;
  for (int k = 0; k < N_AXES; ++k) {
    const AxisSnapshot& a = snap.axes[k];
    if (!a.has_feedback) return std::nullopt;
    t = k == 0 ? a.feedback_time : std::min(t, a.feedback_time);  // the time the drives reported them
  }
  if (t == last_t_) return std::nullopt;
  last_t_ = t;
  std::vector<uint8_t> msg = tmpl_;
  const int64_t ns = std::llround(t * 1e9);
  int64_t sec = ns / 1000000000, nsec = ns % 1000000000;
  if (nsec < 0) {  // floor division, as the Python encoder
    nsec += 1000000000;
    --sec;
  }
  const int32_t s32 = static_cast<int32_t>(sec);
  const uint32_t n32 = static_cast<uint32_t>(nsec);
  std::memcpy(msg.data() + 4, &s32, 4);
  std::memcpy(msg.data() + 8, &n32, 4);
  for (int k = 0; k < N_AXES; ++k) {
    std::memcpy(msg.data() + pos_at_ + 8 * k, &snap.axes[k].position, 8);
    std::memcpy(msg.data() + vel_at_ + 8 * k, &snap.axes[k].velocity, 8);
  }
  return msg;
}

// ---- the thread ------------------------------------------------------------------------------
namespace {

void* heap_allocate(size_t n, void*) { return std::malloc(n); }
void heap_deallocate(void* p, void*) { std::free(p); }
void* heap_reallocate(void* p, size_t n, void*) { return std::realloc(p, n); }
void* heap_zero_allocate(size_t n, size_t size, void*) { return std::calloc(n, size); }

constexpr size_t TAKE_BUFFER = 16384;  // a setpoint message is about 1.4 kB

}  // namespace

FeedbackPath::FeedbackPath(uintptr_t subscription, uintptr_t joint_states, const std::array<std::string, N_AXES>& names,
                           JointStateFeed feed, double feedback_period_s, int priority)
    : subscription_(subscription),
      joint_states_(joint_states),
      feedback_period_s_(feedback_period_s),
      priority_(priority),
      rule_(names),
      feed_(std::move(feed)) {
  if (subscription == 0 || joint_states == 0) throw std::invalid_argument("a subscription or publisher at address 0");
  if (!(feedback_period_s > 0.0)) throw std::invalid_argument("feedback_period_s must be positive");
  void* rcl = loaded_library("librcl.so");
  if (rcl == nullptr) throw std::runtime_error("librcl.so is not loaded in this process (import rclpy first)");
  take_ = reinterpret_cast<RclTakeFn>(dlsym(rcl, "rcl_take_serialized_message"));
  publish_ = reinterpret_cast<RclPublishFn>(dlsym(rcl, "rcl_publish_serialized_message"));
  if (take_ == nullptr || publish_ == nullptr)
    throw std::runtime_error("librcl.so has no rcl_take_serialized_message or rcl_publish_serialized_message");
  if (void* rcutils = loaded_library("librcutils.so"))
    reset_error_ = reinterpret_cast<void (*)()>(dlsym(rcutils, "rcutils_reset_error"));
  taken_.buffer = static_cast<uint8_t*>(std::malloc(TAKE_BUFFER));
  if (taken_.buffer == nullptr) throw std::bad_alloc();
  taken_.buffer_capacity = TAKE_BUFFER;
  taken_.allocator = {heap_allocate, heap_deallocate, heap_reallocate, heap_zero_allocate, nullptr};
}

FeedbackPath::~FeedbackPath() {
  stop();
  std::free(taken_.buffer);
}

void FeedbackPath::attach(Core* core) {
  std::lock_guard<std::mutex> lk(mu_);
  core_ = core;
}

void FeedbackPath::set_active(bool active) {
  std::lock_guard<std::mutex> lk(mu_);
  active_ = active;
}

void FeedbackPath::start() {
  if (running_.exchange(true)) return;
  thread_ = std::thread([this] { run(); });
}

void FeedbackPath::stop() {
  {
    std::lock_guard<std::mutex> lk(mu_);
    running_.store(false);
  }
  cv_.notify_one();
  if (thread_.joinable()) thread_.join();
}

FeedbackCounters FeedbackPath::counters() const {
  std::lock_guard<std::mutex> lk(mu_);
  FeedbackCounters c = counters_;
  c.take = rule_.counters();
  return c;
}

std::vector<StreamSeen> FeedbackPath::streams() const {
  std::lock_guard<std::mutex> lk(mu_);
  return rule_.streams();
}

uint64_t FeedbackPath::followed() const {
  std::lock_guard<std::mutex> lk(mu_);
  return rule_.followed();
}

std::vector<TakeRefusal> FeedbackPath::pop_refusals() {
  std::lock_guard<std::mutex> lk(mu_);
  return rule_.pop_refusals();
}

void FeedbackPath::take_all(Core& core, const Snapshot& now) {
  std::vector<std::vector<uint8_t>> messages;
  alignas(16) unsigned char info[512] = {};  // rmw_message_info_t (not read)
  while (true) {
    taken_.buffer_length = 0;
    const int ret = take_(reinterpret_cast<const void*>(subscription_), &taken_, info, nullptr);
    if (ret == RCL_RET_SUBSCRIPTION_TAKE_FAILED) break;
    if (ret != RCL_RET_OK) {
      ++counters_.failed;
      counters_.last_error = ret;
      if (reset_error_ != nullptr) reset_error_();
      break;
    }
    messages.emplace_back(taken_.buffer, taken_.buffer + taken_.buffer_length);
  }
  rule_.take(messages, core, core.period_ns() * 1e-9, now);
}

void FeedbackPath::publish_feedback(const Snapshot& now) {
  std::optional<std::vector<uint8_t>> msg = feed_.next(now);
  if (!msg) return;
  SerializedMessage out{msg->data(), msg->size(), msg->size(), {}};
  const int ret = publish_(reinterpret_cast<const void*>(joint_states_), &out, nullptr);
  if (ret == RCL_RET_OK) {
    ++counters_.joint_states;
  } else {
    ++counters_.failed;
    counters_.last_error = ret;
    if (reset_error_ != nullptr) reset_error_();
  }
}

void FeedbackPath::run() {
  pthread_setname_np(pthread_self(), "bridge-feedback");
  realtime_.store(set_realtime(priority_));
  const int64_t feedback_ns = std::llround(feedback_period_s_ * 1e9);
  std::unique_lock<std::mutex> lk(mu_);
  int64_t next_take = monotonic_ns(), next_feedback = next_take;
  Snapshot snap;
  while (running_.load()) {
    ++counters_.wakes;
    const int64_t now = monotonic_ns();
    const int64_t interval = std::llround(rule_.take_interval() * 1e9);
    // what falls due within half a take interval is done in this wake too: one wake for both
    // where their periods nearly meet
    const int64_t soon = now + interval / 2;
    const bool take_due = soon >= next_take, feedback_due = soon >= next_feedback;
    if (core_ != nullptr && ((take_due && active_) || feedback_due)) core_->snapshot(snap);  // one a wake
    if (take_due) {
      if (active_ && core_ != nullptr) take_all(*core_, snap);
      next_take = now + std::llround(rule_.take_interval() * 1e9);
    }
    if (feedback_due) {
      if (core_ != nullptr) publish_feedback(snap);
      next_feedback += feedback_ns;
      if (next_feedback < now) next_feedback = now + feedback_ns;
    }
    // libstdc++ waits on CLOCK_MONOTONIC for steady_clock, the clock of the deadlines
    const std::chrono::steady_clock::time_point at{std::chrono::nanoseconds(std::min(next_take, next_feedback))};
    cv_.wait_until(lk, at, [this] { return !running_.load(); });
  }
}

}  // namespace fivebar
