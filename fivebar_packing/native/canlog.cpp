// The candump log (canlog.hpp): lines as python-can's CanutilsLogWriter writes them, the file
// and its drain thread, and the core's calls that open, flush and close it.
#include "canlog.hpp"

#include <fcntl.h>
#include <pthread.h>
#include <sched.h>
#include <time.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>

#include "core_impl.hpp"

namespace fivebar {

namespace {

constexpr size_t BUFFER_BYTES = 64 * 1024;
constexpr size_t FRAMES_PER_DRAIN = 100000;  // as the Python writer's pop_log(max=100000)
constexpr char HEX[] = "0123456789ABCDEF";

// python-can's f"{x:0{width}X}": at least `width` digits, more when the value needs them.
char* hex_id(char* p, uint32_t v, int width) {
  char tmp[8];
  int n = 0;
  do {
    tmp[n++] = HEX[v & 0xF];
    v >>= 4;
  } while (v);
  for (int i = n; i < width; ++i) *p++ = '0';
  while (n) *p++ = tmp[--n];
  return p;
}

// "%f" of the stamp, as Python's f"{x:f}" prints it (both round the exact binary value).
size_t print_stamp(double ts, char* out) {
  const int n = std::snprintf(out, CANLOG_MAX_STAMP, "%f", ts);
  return n < 0 ? 0 : std::min<size_t>(static_cast<size_t>(n), CANLOG_MAX_STAMP - 1);
}

double wall_now() {
  timespec t{};
  clock_gettime(CLOCK_REALTIME, &t);
  return static_cast<double>(t.tv_sec) + static_cast<double>(t.tv_nsec) * 1e-9;
}

bool digits_only(const std::string& s) {
  if (s.empty()) return false;
  for (const char c : s)
    if (c < '0' || c > '9') return false;
  return true;
}

}  // namespace

size_t candump_line(const Frame& f, const char* stamp, size_t stamp_len, const std::string& channel, char* out) {
  // CanutilsLogWriter.on_message_received, branch by branch (python-can 4.6).
  char* p = out;
  *p++ = '(';
  std::memcpy(p, stamp, stamp_len);
  p += stamp_len;
  *p++ = ')';
  *p++ = ' ';
  std::memcpy(p, channel.data(), channel.size());
  p += channel.size();
  *p++ = ' ';
  const bool error = f.flags & FLAG_ERROR;
  if (error)
    p = hex_id(p, 0x20000000u | 0x00000080u, 8);  // CAN_ERR_FLAG | CAN_ERR_BUSERROR
  else
    p = hex_id(p, f.id, (f.flags & FLAG_EXTENDED) ? 8 : 3);
  *p++ = '#';
  if (f.flags & FLAG_RTR) {
    *p++ = 'R';
  } else {
    const int n = std::min<int>(f.len, 8);
    for (int i = 0; i < n; ++i) {
      *p++ = HEX[f.data[i] >> 4];
      *p++ = HEX[f.data[i] & 0xF];
    }
  }
  if (!error) {
    *p++ = ' ';
    *p++ = (f.flags & FLAG_TX) ? 'T' : 'R';
  }
  *p++ = '\n';
  return static_cast<size_t>(p - out);
}

int CanLog::open(const std::string& path, double wall_offset_s, const std::string& channel, double drain_s,
                 std::string* why) {
  std::lock_guard<std::mutex> life(life_mu_);
  std::lock_guard<std::mutex> g(mu_);
  const auto refuse = [why](int e, std::string text) {
    if (why) *why = std::move(text);
    return e;
  };
  if (fd_ >= 0) return refuse(EEXIST, "a CAN log is open already: " + path_);
  if (!std::isfinite(wall_offset_s) || std::fabs(wall_offset_s) > CANLOG_MAX_OFFSET_S)
    return refuse(EINVAL, "wall_offset_s must be a finite clock offset, got " + std::to_string(wall_offset_s));
  if (channel.empty() || channel.size() > CANLOG_MAX_CHANNEL)
    return refuse(EINVAL, "the CAN log's channel name must have 1.." + std::to_string(CANLOG_MAX_CHANNEL) +
                              " characters, got " + std::to_string(channel.size()));
  for (const char c : channel)
    if (static_cast<unsigned char>(c) <= ' ' || c == 0x7F)
      return refuse(EINVAL, "the CAN log's channel name '" + channel + "' has a space or a control character "
                            "(a candump line splits at spaces)");
  if (!(drain_s >= 0.0) || drain_s > 10.0) return refuse(EINVAL, "drain_s must lie in 0..10 s");
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0666);
  if (fd < 0) return refuse(errno, std::strerror(errno));
  fd_ = fd;
  error_ = 0;
  path_ = path;
  channel_ = digits_only(channel) ? "can" + channel : channel;  // python-can names a number so
  wall_offset_s_ = wall_offset_s;
  have_first_ = false;
  noted_lost_ = 0;
  buf_.assign(BUFFER_BYTES, '\0');
  used_ = 0;
  cached_len_ = 0;
  stop_ = false;
  if (drain_s > 0.0) thread_ = std::thread([this, drain_s] { run(drain_s); });
  if (why) why->clear();
  return 0;
}

void CanLog::run(double drain_s) {
  pthread_setname_np(pthread_self(), "can_log");
  sched_param sp{};
  pthread_setschedparam(pthread_self(), SCHED_OTHER, &sp);  // never a real-time thread's priority
  const auto period = std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::duration<double>(drain_s));
  std::unique_lock<std::mutex> lk(mu_);
  while (!stop_) {
    wake_.wait_for(lk, period, [this] { return stop_; });
    drain();
    write_out();
  }
}

int CanLog::flush() {
  std::lock_guard<std::mutex> g(mu_);
  if (fd_ < 0) return 0;  // none open (a closed one reported its error at close)
  drain();
  write_out();
  return error_;
}

int CanLog::close() {
  std::lock_guard<std::mutex> life(life_mu_);
  {
    std::lock_guard<std::mutex> g(mu_);
    if (fd_ < 0) return 0;
    stop_ = true;
  }
  wake_.notify_all();
  if (thread_.joinable()) thread_.join();
  std::lock_guard<std::mutex> g(mu_);
  drain();
  write_out();
  if (::fsync(fd_) != 0 && !error_ && errno != EINVAL) error_ = errno;  // EINVAL: a pipe or device
  if (::close(fd_) != 0 && !error_) error_ = errno;
  fd_ = -1;
  buf_ = {};
  return error_;
}

bool CanLog::is_open() const {
  std::lock_guard<std::mutex> g(mu_);
  return fd_ >= 0;
}

std::string CanLog::path() const {
  std::lock_guard<std::mutex> g(mu_);
  return path_;
}

void CanLog::drain() {
  Frame f;
  bool any = false;
  double last_stamp = 0.0;
  for (size_t k = 0; k < FRAMES_PER_DRAIN && pop_(f); ++k) {
    const double ts = static_cast<double>(f.t_ns) * 1e-9 + wall_offset_s_;
    last_stamp = ts;
    any = true;
    if (!have_first_) {
      have_first_ = true;
      first_ts_ = ts;
    }
    // python-can writes a stamp before the first frame's as the first frame's
    const double shown = ts < first_ts_ ? first_ts_ : ts;
    if (!cached_len_ || shown != cached_ts_) {
      cached_ts_ = shown;
      cached_len_ = print_stamp(shown, cached_text_);
    }
    if (used_ + CANLOG_MAX_LINE > buf_.size()) write_out();
    used_ += candump_line(f, cached_text_, cached_len_, channel_, buf_.data() + used_);
  }
  const uint64_t lost = lost_();
  // The ring keeps the oldest frames: the lost ones came after the last frame written.
  if (lost > noted_lost_) note_lost(lost, any ? last_stamp : wall_now());
}

void CanLog::write_out() {
  const char* p = buf_.data();
  size_t left = used_;
  used_ = 0;
  while (left && !error_) {
    const ssize_t n = ::write(fd_, p, left);
    if (n < 0) {
      if (errno == EINTR) continue;
      error_ = errno;  // the rest is dropped: the log stops here, flush and close report it
      break;
    }
    p += n;
    left -= static_cast<size_t>(n);
  }
}

void CanLog::note_lost(uint64_t lost, double stamp) {
  // candump .log has no comments: a note beside it, as the Python writer kept
  char line[160];
  const int n = std::snprintf(line, sizeof line, "%f fivebar motor core: %llu frames lost from this log (ring full)\n",
                              stamp, static_cast<unsigned long long>(lost - noted_lost_));
  noted_lost_ = lost;
  const int fd = ::open((path_ + ".lost").c_str(), O_WRONLY | O_CREAT | O_APPEND | O_CLOEXEC, 0666);
  if (fd < 0) {
    if (!error_) error_ = errno;
    return;
  }
  if (n > 0 && ::write(fd, line, static_cast<size_t>(n)) != n && !error_) error_ = errno ? errno : EIO;
  ::close(fd);
}

// ---- the core's face ------------------------------------------------------------------------------
bool Core::open_log(const std::string& path, double wall_offset_s, const std::string& channel, double drain_s,
                    int* err, std::string* why) {
  const int e = impl_->canlog.open(path, wall_offset_s, channel, drain_s, why);
  if (err) *err = e;
  return e == 0;
}

int Core::flush_log() { return impl_->canlog.flush(); }
int Core::close_log() { return impl_->canlog.close(); }
std::string Core::log_path() const { return impl_->canlog.path(); }

}  // namespace fivebar
