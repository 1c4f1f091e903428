#include "socketcan.hpp"

#include <linux/can.h>
#include <linux/can/error.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <fcntl.h>
#include <stdexcept>

namespace fivebar {

SocketCanBus::SocketCanBus(const std::string& ifname) : ifname_(ifname) {
  std::snprintf(error_, sizeof error_, "SocketCAN %s is not open", ifname.c_str());
}

void SocketCanBus::close() {
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

void SocketCanBus::open() {
  close();
  const std::string& ifname = ifname_;
  auto fail = [&](const char* what) {
    const std::string text = "SocketCAN " + ifname + ": " + what + ": " + std::strerror(errno);
    if (fd_ >= 0) ::close(fd_);
    fd_ = -1;
    throw std::runtime_error(text);
  };
  if (ifname.size() >= IFNAMSIZ) {
    errno = ENAMETOOLONG;
    fail("interface name");
  }
  fd_ = ::socket(PF_CAN, SOCK_RAW, CAN_RAW);
  if (fd_ < 0) fail("socket");
  const unsigned index = if_nametoindex(ifname.c_str());
  if (index == 0) fail("no such interface (ip link show)");
  can_err_mask_t errors = CAN_ERR_MASK;
  if (setsockopt(fd_, SOL_CAN_RAW, CAN_RAW_ERR_FILTER, &errors, sizeof errors) < 0) fail("error filter");
  sockaddr_can addr{};
  addr.can_family = AF_CAN;
  addr.can_ifindex = static_cast<int>(index);
  if (bind(fd_, reinterpret_cast<sockaddr*>(&addr), sizeof addr) < 0) fail("bind");
  if (fcntl(fd_, F_SETFL, fcntl(fd_, F_GETFL) | O_NONBLOCK) < 0) fail("non-blocking");
  error_[0] = '\0';
}

SocketCanBus::~SocketCanBus() { close(); }

bool SocketCanBus::recv(Frame& f) {
  if (fd_ < 0) return false;
  can_frame cf{};
  const ssize_t n = ::read(fd_, &cf, sizeof cf);
  if (n != static_cast<ssize_t>(sizeof cf)) return false;  // EAGAIN: nothing waiting
  f = Frame{};
  if (cf.can_id & CAN_ERR_FLAG) {
    f.flags |= FLAG_ERROR;
    f.id = cf.can_id & CAN_ERR_MASK;
  } else if (cf.can_id & CAN_EFF_FLAG) {
    f.flags |= FLAG_EXTENDED;
    f.id = cf.can_id & CAN_EFF_MASK;
  } else {
    f.id = cf.can_id & CAN_SFF_MASK;
  }
  if (cf.can_id & CAN_RTR_FLAG) f.flags |= FLAG_RTR;
  f.len = cf.len > 8 ? 8 : cf.len;
  std::memcpy(f.data, cf.data, f.len);
  return true;
}

bool SocketCanBus::send(const Frame& f) {
  if (fd_ < 0) return false;  // error_ says it is not open
  can_frame cf{};
  cf.can_id = (f.flags & FLAG_EXTENDED) ? (f.id & CAN_EFF_MASK) | CAN_EFF_FLAG : f.id & CAN_SFF_MASK;
  if (f.flags & FLAG_RTR) cf.can_id |= CAN_RTR_FLAG;
  cf.len = f.len > 8 ? 8 : f.len;
  std::memcpy(cf.data, f.data, cf.len);
  if (::write(fd_, &cf, sizeof cf) == static_cast<ssize_t>(sizeof cf)) return true;
  std::snprintf(error_, sizeof error_, "%s", errno == ENOBUFS ? "transmit buffer full (ENOBUFS)" : std::strerror(errno));
  return false;
}

}  // namespace fivebar
