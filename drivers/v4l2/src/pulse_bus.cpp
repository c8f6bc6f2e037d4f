#include "polarig/drivers/v4l2/pulse_bus.h"

namespace polarig::drivers::v4l2 {

int PulseBus::subscribe(Listener l) {
  std::lock_guard<std::mutex> g(mutex_);
  const int token = next_++;
  listeners_[token] = std::move(l);
  return token;
}

void PulseBus::unsubscribe(int token) {
  std::lock_guard<std::mutex> g(mutex_);
  listeners_.erase(token);
}

void PulseBus::publish(TimeNs pulse_ns) {
  std::lock_guard<std::mutex> g(mutex_);
  for (auto& [token, l] : listeners_) l(pulse_ns);
}

std::size_t PulseBus::listeners() const {
  std::lock_guard<std::mutex> g(mutex_);
  return listeners_.size();
}

PulseBus& defaultPulseBus() {
  static PulseBus bus;
  return bus;
}

}  // namespace polarig::drivers::v4l2
