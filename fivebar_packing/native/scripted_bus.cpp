#include "scripted_bus.hpp"

namespace fivebar {

bool ScriptedBus::recv(Frame& f) {
  std::lock_guard<std::mutex> g(mu_);
  if (rx_.empty()) return false;
  f = rx_.front();
  rx_.pop_front();
  return true;
}

bool ScriptedBus::send(const Frame& f) {
  std::lock_guard<std::mutex> g(mu_);
  if (fail_left_ > 0) {
    --fail_left_;
    error_ = why_;
    return false;
  }
  sent_.push_back(f);
  return true;
}

const char* ScriptedBus::error() const {
  std::lock_guard<std::mutex> g(mu_);
  return error_.c_str();  // stays valid until the next failing send
}

void ScriptedBus::push_rx(const Frame& f) {
  std::lock_guard<std::mutex> g(mu_);
  rx_.push_back(f);
}

std::vector<Frame> ScriptedBus::take_sent() {
  std::lock_guard<std::mutex> g(mu_);
  std::vector<Frame> out;
  out.swap(sent_);
  return out;
}

void ScriptedBus::fail_sends(int n, const std::string& why) {
  std::lock_guard<std::mutex> g(mu_);
  fail_left_ = n;
  why_ = why;
}

}  // namespace fivebar
