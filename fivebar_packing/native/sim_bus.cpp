// The simulated drives' bus (see sim.hpp): every frame sent reaches each drive at once; their
// answers queue until the core reads them.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <memory>
#include <string>
#include <vector>

#include "sim.hpp"

namespace fivebar {

namespace {
struct BusCmd {
  enum Kind : uint8_t { ERROR_FRAME, FAIL_SENDS } kind = ERROR_FRAME;
  int n = 0;
  char why[128] = "";
};
constexpr double kTwoPi = 6.283185307179586;

// The linkage's dynamics at one pose, from the periodic table (bilinear).
struct Dyn {
  double m11, m12, m22, c1[3], c5[3], g1, g5;
};

class Load {
 public:
  Load() = default;
  explicit Load(const SimLoadConfig& c) : cfg_(c) {
    const size_t want = static_cast<size_t>(SimLoadConfig::kEntries) * static_cast<size_t>(c.n) * static_cast<size_t>(c.n);
    if (c.n < 2 || c.values.size() != want)
      throw std::invalid_argument("load model: need n >= 2 and 11 * n * n values, got n = " + std::to_string(c.n) +
                                  " and " + std::to_string(c.values.size()) + " values");
    if (c.curve_speed.size() < 2 || c.curve_speed.size() != c.curve_torque.size() || c.curve_speed[0] != 0.0)
      throw std::invalid_argument("load model: the torque curve needs two or more (speed, torque) points from 0 rad/s");
    for (size_t i = 1; i < c.curve_speed.size(); ++i)
      if (!(c.curve_speed[i] > c.curve_speed[i - 1])) throw std::invalid_argument("load model: curve speeds must rise");
    for (double v : c.values)
      if (!std::isfinite(v)) throw std::invalid_argument("load model: a table value is not finite");
    for (int k = 0; k < 2; ++k)
      if (!(std::isfinite(c.counts_per_rad[k]) && c.counts_per_rad[k] != 0.0))
        throw std::invalid_argument("load model: counts_per_rad must be finite and not 0");
    active_ = true;
  }
  bool active() const { return active_; }
  const SimLoadConfig& cfg() const { return cfg_; }

  Dyn at(double th1, double th5) const {
    const int n = cfg_.n;
    const double h = kTwoPi / n;
    double x = std::fmod(th1, kTwoPi), y = std::fmod(th5, kTwoPi);
    if (x < 0) x += kTwoPi;
    if (y < 0) y += kTwoPi;
    x /= h;
    y /= h;
    const int i0 = std::min(static_cast<int>(x), n - 1), j0 = std::min(static_cast<int>(y), n - 1);
    const double fx = x - i0, fy = y - j0;
    const int i1 = (i0 + 1) % n, j1 = (j0 + 1) % n;
    double e[SimLoadConfig::kEntries];
    const size_t nn = static_cast<size_t>(n) * static_cast<size_t>(n);
    for (int k = 0; k < SimLoadConfig::kEntries; ++k) {
      const double* v = cfg_.values.data() + static_cast<size_t>(k) * nn;
      auto g = [&](int i, int j) { return v[static_cast<size_t>(i) * static_cast<size_t>(n) + static_cast<size_t>(j)]; };
      e[k] = g(i0, j0) * (1 - fx) * (1 - fy) + g(i1, j0) * fx * (1 - fy) + g(i0, j1) * (1 - fx) * fy + g(i1, j1) * fx * fy;
    }
    return Dyn{e[0], e[1], e[2], {e[3], e[4], e[5]}, {e[6], e[7], e[8]}, e[9], e[10]};
  }

  // Peak torque at the crank at |speed| (0 beyond the curve).
  double peak(double speed) const {
    const std::vector<double>& s = cfg_.curve_speed;
    const std::vector<double>& t = cfg_.curve_torque;
    const double w = std::fabs(speed);
    if (w > s.back()) return 0.0;
    const size_t i = static_cast<size_t>(std::upper_bound(s.begin(), s.end(), w) - s.begin());
    if (i >= s.size()) return t.back();
    const double f = (w - s[i - 1]) / (s[i] - s[i - 1]);
    return t[i - 1] + f * (t[i] - t[i - 1]);
  }

 private:
  SimLoadConfig cfg_;
  bool active_ = false;
};
}  // namespace

struct SimBus::Impl {
  std::vector<std::unique_ptr<SimDrive>> drives;
  std::vector<Frame> queue;  // answers not yet received, from `head`
  size_t head = 0;
  std::vector<Frame> scratch;
  int64_t now_ns = 0;
  int fail_left = 0;
  char why[128] = "";
  MpscRing<BusCmd, 64> cmds;
  Load load;
  int load_drive[2] = {-1, -1};

  // Before a SYNC: the torque each following drive's lag asks for; where one passes the peak
  // curve, it is held there (its sign kept) and the accelerations solved from the dynamics (the
  // other drive's kept while its own torque stays within its curve; both held: M a = tau - h - G).
  void limit_torques() {
    const SimLoadConfig& c = load.cfg();
    double q[2] = {0, 0}, w[2] = {0, 0}, a[2] = {0, 0};
    bool follows[2] = {false, false};
    for (int k = 0; k < 2; ++k) {
      double p = 0, v = 0, acc = 0;
      SimDrive& d = *drives[static_cast<size_t>(load_drive[k])];
      follows[k] = d.csp_demand(now_ns, p, v, acc);
      if (!follows[k]) {
        p = d.position_counts();
        v = d.velocity_counts();
        acc = 0.0;  // at rest, or on its own ramp: taken as steady for the coupling
      }
      q[k] = (p - static_cast<double>(c.zero_offset[k])) / c.counts_per_rad[k];
      w[k] = v / c.counts_per_rad[k];
      a[k] = acc / c.counts_per_rad[k];
    }
    if (!follows[0] && !follows[1]) return;
    const Dyn m = load.at(q[0], q[1]);
    const double quad[3] = {w[0] * w[0], w[0] * w[1], w[1] * w[1]};
    const double bias[2] = {m.c1[0] * quad[0] + m.c1[1] * quad[1] + m.c1[2] * quad[2] + m.g1,
                            m.c5[0] * quad[0] + m.c5[1] * quad[1] + m.c5[2] * quad[2] + m.g5};
    const double M[2][2] = {{m.m11, m.m12}, {m.m12, m.m22}};
    const double peak[2] = {load.peak(w[0]), load.peak(w[1])};
    auto torque = [&](int k) { return M[k][0] * a[0] + M[k][1] * a[1] + bias[k]; };
    for (int k = 0; k < 2; ++k)
      if (follows[k]) drives[static_cast<size_t>(load_drive[k])]->note_torque_use(
          peak[k] > 0 ? std::fabs(torque(k)) / peak[k] : (std::fabs(torque(k)) > 0 ? 1e9 : 0.0));
    bool held[2] = {false, false};
    double tau[2] = {0, 0};
    for (int round = 0; round < 2; ++round) {
      bool changed = false;
      for (int k = 0; k < 2; ++k) {
        const double tk = torque(k);
        if (follows[k] && !held[k] && std::fabs(tk) > peak[k]) {
          held[k] = true;
          tau[k] = std::copysign(peak[k], tk);
          changed = true;
        }
      }
      if (!changed) break;
      if (held[0] && held[1]) {
        const double det = M[0][0] * M[1][1] - M[0][1] * M[1][0];
        const double r0 = tau[0] - bias[0], r1 = tau[1] - bias[1];
        a[0] = (r0 * M[1][1] - r1 * M[0][1]) / det;
        a[1] = (M[0][0] * r1 - M[1][0] * r0) / det;
      } else {
        const int k = held[0] ? 0 : 1, o = 1 - k;
        a[k] = (tau[k] - M[k][o] * a[o] - bias[k]) / M[k][k];
      }
    }
    for (int k = 0; k < 2; ++k)
      if (held[k]) drives[static_cast<size_t>(load_drive[k])]->impose_acceleration(a[k] * c.counts_per_rad[k]);
  }

  void take_commands() {
    BusCmd c;
    while (cmds.pop(c)) {
      if (c.kind == BusCmd::ERROR_FRAME) {
        Frame f;
        f.t_ns = now_ns;
        f.id = 0x04;  // CAN_ERR_CRTL: controller problem
        f.flags = FLAG_ERROR;
        f.len = 8;
        queue.push_back(f);
      } else {
        fail_left = c.n;
        std::memcpy(why, c.why, sizeof why);
      }
    }
  }

  void collect() {
    if (head > 0 && head == queue.size()) {
      queue.clear();
      head = 0;
    } else if (head > 256 && head * 2 > queue.size()) {
      queue.erase(queue.begin(), queue.begin() + static_cast<std::ptrdiff_t>(head));
      head = 0;
    }
    queue.insert(queue.end(), scratch.begin(), scratch.end());
    scratch.clear();
  }
};

SimBus::SimBus(const std::vector<SimDriveConfig>& drives, const SimLoadConfig& load) : impl_(new Impl) {
  for (const SimDriveConfig& c : drives) impl_->drives.emplace_back(new SimDrive(c));
  if (load.n > 0) {
    impl_->load = Load(load);
    for (int k = 0; k < 2; ++k) {
      impl_->load_drive[k] = drive_index(load.node_id[k]);
      if (impl_->load_drive[k] < 0)
        throw std::invalid_argument("load model: no simulated drive with node id " + std::to_string(load.node_id[k]));
    }
    if (impl_->load_drive[0] == impl_->load_drive[1])
      throw std::invalid_argument("load model: the two cranks need different node ids");
  }
  impl_->queue.reserve(256);
  impl_->scratch.reserve(64);
}

SimBus::~SimBus() = default;

void SimBus::advance(int64_t t_ns) {
  Impl& b = *impl_;
  b.now_ns = t_ns;
  b.take_commands();
  for (auto& d : b.drives) d->advance(t_ns, b.scratch);
  b.collect();
}

bool SimBus::recv(Frame& f) {
  Impl& b = *impl_;
  b.take_commands();
  if (b.head >= b.queue.size()) return false;
  f = b.queue[b.head++];
  return true;
}

bool SimBus::send(const Frame& f) {
  Impl& b = *impl_;
  b.take_commands();
  if (b.fail_left > 0) {
    --b.fail_left;
    return false;
  }
  if (b.load.active() && f.id == COB_SYNC && !(f.flags & (FLAG_ERROR | FLAG_RTR | FLAG_EXTENDED))) b.limit_torques();
  for (auto& d : b.drives) d->on_frame(f, b.now_ns, b.scratch);
  b.collect();
  return true;
}

const char* SimBus::error() const { return impl_->why; }

void SimBus::inject_error_frame() {
  BusCmd c;
  c.kind = BusCmd::ERROR_FRAME;
  impl_->cmds.push(c);
}

void SimBus::fail_sends(int n, const std::string& why) {
  BusCmd c;
  c.kind = BusCmd::FAIL_SENDS;
  c.n = std::max(0, n);
  std::strncpy(c.why, why.c_str(), sizeof c.why - 1);
  c.why[sizeof c.why - 1] = '\0';
  impl_->cmds.push(c);
}

int SimBus::drive_index(int node_id) const {
  for (size_t i = 0; i < impl_->drives.size(); ++i)
    if (impl_->drives[i]->node_id() == node_id) return static_cast<int>(i);
  return -1;
}

SimDrive& SimBus::drive(int i) { return *impl_->drives.at(static_cast<size_t>(i)); }
int SimBus::n_drives() const { return static_cast<int>(impl_->drives.size()); }

}  // namespace fivebar
