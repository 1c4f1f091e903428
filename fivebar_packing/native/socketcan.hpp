// SocketCAN raw socket: the bus of a real cell. The bitrate is the interface's own setting
// (`ip link set can0 type can bitrate 1000000`); error frames are asked for, so that bus errors
// and bus-off reach the core as FLAG_ERROR frames.
#pragma once

#include <string>

#include "frame.hpp"

namespace fivebar {

class SocketCanBus : public Bus {
 public:
  explicit SocketCanBus(const std::string& ifname);  // not open yet: bring-up opens it
  void open();  // std::runtime_error naming the interface and errno; again after a failure or close
  void close();
  ~SocketCanBus() override;
  SocketCanBus(const SocketCanBus&) = delete;
  SocketCanBus& operator=(const SocketCanBus&) = delete;

  bool recv(Frame& f) override;
  bool send(const Frame& f) override;
  const char* error() const override { return error_; }

 private:
  std::string ifname_;
  int fd_ = -1;
  char error_[128] = "";
};

}  // namespace fivebar
