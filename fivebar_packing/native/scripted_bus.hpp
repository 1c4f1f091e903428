// A bus for frame-level tests: the test pushes the frames the core will read and takes the
// frames the core sent; sends can be made to fail. A test bus, so a plain mutex guards it.
#pragma once

#include <deque>
#include <mutex>
#include <string>
#include <vector>

#include "frame.hpp"

namespace fivebar {

class ScriptedBus : public Bus {
 public:
  bool recv(Frame& f) override;
  bool send(const Frame& f) override;
  const char* error() const override;

  void push_rx(const Frame& f);           // read by the core at its next step or flush
  std::vector<Frame> take_sent();         // frames sent since the last call
  void fail_sends(int n, const std::string& why);  // the next n sends fail with `why`

 private:
  mutable std::mutex mu_;
  std::deque<Frame> rx_;
  std::vector<Frame> sent_;
  int fail_left_ = 0;
  std::string why_, error_;
};

}  // namespace fivebar
