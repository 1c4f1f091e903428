#include "cdr.hpp"

#include <cstring>

namespace fivebar {
namespace {

// Little-endian CDR; alignment counts from the end of the 4-byte encapsulation header.
class Reader {
 public:
  Reader(const uint8_t* raw, size_t len) : raw_(raw), len_(len) {}

  bool align(size_t n) {
    at_ += (n - (at_ - 4) % n) % n;
    return at_ <= len_;
  }
  bool u32(uint32_t& v) {
    if (!align(4) || len_ - at_ < 4) return false;
    std::memcpy(&v, raw_ + at_, 4);  // the host is little-endian (x86-64, aarch64)
    at_ += 4;
    return true;
  }
  bool i32(int32_t& v) {
    uint32_t u;
    if (!u32(u)) return false;
    std::memcpy(&v, &u, 4);
    return true;
  }
  // A string's bytes (without its NUL) and length.
  bool string(const char*& s, size_t& n) {
    uint32_t size;
    if (!u32(size) || size == 0 || len_ - at_ < size || raw_[at_ + size - 1] != 0) return false;
    s = reinterpret_cast<const char*>(raw_ + at_);
    n = size - 1;
    at_ += size;
    return true;
  }
  // A float64 sequence of `want` values into out (want < 0: any count, skipped).
  bool doubles(int want, double* out) {
    uint32_t count;
    if (!u32(count)) return false;
    if (want >= 0 && count != static_cast<uint32_t>(want)) return false;
    if (count == 0) return true;
    if (!align(8) || (len_ - at_) / 8 < count) return false;
    if (out != nullptr) std::memcpy(out, raw_ + at_, 8 * static_cast<size_t>(count));
    at_ += 8 * static_cast<size_t>(count);
    return true;
  }
  size_t left() const { return len_ - at_; }

  size_t at_ = 4;

 private:
  const uint8_t* raw_;
  size_t len_;
};

bool equals(const char* s, size_t n, const char* name) { return std::strlen(name) == n && std::memcmp(s, name, n) == 0; }

}  // namespace

bool window_from_cdr(const uint8_t* raw, size_t len, const char* const names[N_AXES], CdrWindow& out) {
  static_assert(N_AXES == 2, "the joint order below is a swap of two");
  if (len < 4 || raw[0] != 0 || raw[1] != 1) return false;
  Reader r(raw, len);
  int32_t sec;
  uint32_t nanosec, count;
  const char* s;
  size_t n;
  if (!r.i32(sec) || !r.u32(nanosec) || !r.string(s, n) || !r.u32(count) || count != N_AXES) return false;
  int order[N_AXES] = {-1, -1};  // order[j]: the message's column of names[j]
  for (int k = 0; k < N_AXES; ++k) {
    if (!r.string(s, n)) return false;
    int j = 0;
    while (j < N_AXES && !equals(s, n, names[j])) ++j;
    if (j == N_AXES || order[j] >= 0) return false;  // another joint, or one named twice
    order[j] = k;
  }
  uint32_t points;
  if (!r.u32(points) || points == 0 || points > r.left() / 16) return false;
  out.n = static_cast<int>(points);
  out.t.resize(points);
  out.pos.resize(N_AXES * points);
  out.vel.resize(N_AXES * points);
  out.acc.resize(N_AXES * points);
  // The same arithmetic as the Python reader (ros/windows.py), so both give the same doubles.
  const double t0 = static_cast<double>(sec) + static_cast<double>(nanosec) * 1e-9;
  double v[3][N_AXES];
  for (uint32_t i = 0; i < points; ++i) {
    int32_t tsec;
    uint32_t tnsec;
    if (!r.doubles(N_AXES, v[0]) || !r.doubles(N_AXES, v[1]) || !r.doubles(N_AXES, v[2]) || !r.doubles(-1, nullptr) ||
        !r.i32(tsec) || !r.u32(tnsec))
      return false;
    out.t[i] = t0 + (static_cast<double>(tsec) + static_cast<double>(tnsec) * 1e-9);
    for (int k = 0; k < N_AXES; ++k) {
      out.pos[N_AXES * i + k] = v[0][order[k]];
      out.vel[N_AXES * i + k] = v[1][order[k]];
      out.acc[N_AXES * i + k] = v[2][order[k]];
    }
  }
  return true;
}

}  // namespace fivebar
