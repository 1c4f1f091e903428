// trajectory_msgs/JointTrajectory in CDR (little-endian XCDR1, as rmw_fastrtps writes it) read
// straight into setpoint arrays: the CAN bridge's hot path, without rclpy's conversion to Python
// objects. Only the well-formed case is read here; anything else (a malformed or ragged message,
// other joints) is left to the Python reader, which names what is wrong.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "core.hpp"

namespace fivebar {

struct CdrWindow {
  std::vector<double> t;                  // header.stamp + time_from_start, s
  std::vector<double> pos, vel, acc;      // (n, N_AXES) row-major, in the order of `names`
  int n = 0;
};

// True and `out` filled when `raw` is a JointTrajectory whose joint_names are exactly `names` (in
// either order) and whose every point carries N_AXES positions, velocities and accelerations
// (effort: any); false otherwise, out unspecified.
bool window_from_cdr(const uint8_t* raw, size_t len, const char* const names[N_AXES], CdrWindow& out);

}  // namespace fivebar
