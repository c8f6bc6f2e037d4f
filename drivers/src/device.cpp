#include "polarig/drivers/device.h"

#include <exception>

#include <spdlog/spdlog.h>

namespace polarig::drivers {

std::string toString(DeviceKind k) {
  switch (k) {
    case DeviceKind::Camera: return "camera";
    case DeviceKind::Light: return "light";
    case DeviceKind::Polarizer: return "polarizer";
    case DeviceKind::Trigger: return "trigger";
  }
  return "camera";
}

std::string toString(DeviceState s) {
  switch (s) {
    case DeviceState::Closed: return "closed";
    case DeviceState::Ok: return "ok";
    case DeviceState::Fault: return "fault";
    case DeviceState::Disconnected: return "disconnected";
  }
  return "fault";
}

void Counters::add(const std::string& name, std::uint64_t n) {
  std::lock_guard<std::mutex> g(mutex_);
  values_[name] += n;
}

void Counters::set(const std::string& name, std::uint64_t v) {
  std::lock_guard<std::mutex> g(mutex_);
  values_[name] = v;
}

std::uint64_t Counters::get(const std::string& name) const {
  std::lock_guard<std::mutex> g(mutex_);
  auto it = values_.find(name);
  return it == values_.end() ? 0 : it->second;
}

nlohmann::json Counters::toJson() const {
  std::lock_guard<std::mutex> g(mutex_);
  nlohmann::json j = nlohmann::json::object();
  for (const auto& [k, v] : values_) j[k] = v;
  return j;
}

Status BackendBase::injectFault(const std::string& fault, int /*count*/) {
  return makeError(ErrorCode::NotFound, "no_such_device",
                   "fault injection (" + fault + ") needs a simulated device");
}

Device::Device(std::string id, DeviceKind kind, std::string backend_name, DeviceTiming timing)
    : id_(std::move(id)), kind_(kind), backend_name_(std::move(backend_name)), timing_(timing) {}

void Device::setStateListener(StateListener l) {
  std::lock_guard<std::mutex> g(listener_mutex_);
  listener_ = std::move(l);
}

void Device::setState(DeviceState s, const std::string& reason) {
  const DeviceState old = state_.exchange(s);
  if (old == s) return;
  if (s == DeviceState::Ok || s == DeviceState::Closed)
    spdlog::info("device {}: {} -> {}", id_, toString(old), toString(s));
  else
    spdlog::warn("device {}: {} -> {} ({})", id_, toString(old), toString(s), reason);
  StateListener l;
  {
    std::lock_guard<std::mutex> g(listener_mutex_);
    l = listener_;
  }
  if (l) l(id_, s, reason);
}

Status Device::open() {
  std::lock_guard<PiMutex> g(call_mutex_);
  Status st = [&]() -> Status {
    try {
      return backendBase().open();
    } catch (const std::exception& e) {
      return deviceError(id_, "open_failed", id_ + ": cannot open: " + e.what());
    }
  }();
  if (!st) {
    Error e = std::move(st).error();
    if (e.device.empty()) e.device = id_;
    setState(DeviceState::Fault, e.message);
    return e;
  }
  setState(DeviceState::Ok, "opened");
  return {};
}

void Device::close() {
  std::lock_guard<PiMutex> g(call_mutex_);
  try {
    backendBase().close();
  } catch (const std::exception& e) {
    spdlog::warn("device {}: close threw: {}", id_, e.what());
  }
  setState(DeviceState::Closed, "closed");
}

Status Device::recover() {
  std::lock_guard<PiMutex> g(call_mutex_);
  if (state() == DeviceState::Ok) return {};
  Status st = [&]() -> Status {
    try {
      return backendBase().recover();
    } catch (const std::exception& e) {
      return deviceError(id_, "recover_failed", e.what());
    }
  }();
  if (!st) return st;
  counters_.add("recoveries");
  setState(DeviceState::Ok, "recovered");
  return {};
}

bool Device::linkUp() {
  bool lost = false;
  {
    std::lock_guard<PiMutex> g(call_mutex_);
    lost = backendBase().disconnected();
  }
  if (lost) setState(DeviceState::Disconnected, id_ + ": link lost");
  return !lost;
}

bool Device::checkLink() {
  bool lost = false;
  {
    std::lock_guard<PiMutex> g(call_mutex_);
    if (state() == DeviceState::Closed) return false;
    lost = backendBase().disconnected() || !backendBase().probeLink();
  }
  if (lost) setState(DeviceState::Disconnected, id_ + ": link lost (no answer to a link check)");
  return !lost;
}

Status Device::injectFault(const std::string& fault, int count) {
  std::lock_guard<PiMutex> g(call_mutex_);
  Status st = backendBase().injectFault(fault, count);
  if (st) {
    counters_.add("faults_injected");
    spdlog::info("device {}: injected fault {} x{}", id_, fault, count);
  }
  return st;
}

Status Device::guarded(const char* op, const std::function<Status()>& call) {
  // A faulted device may still be asked again: a transient fault (a timeout)
  // heals when the next command succeeds. A disconnected one first needs a
  // working link, which only recover() or the back end itself restores.
  const DeviceState s = state();
  if (s == DeviceState::Closed)
    return deviceError(id_, "not_open", id_ + " is not open (" + op + ")");
  counters_.add(std::string(op) + "_calls");
  Status st = [&]() -> Status {
    try {
      return call();
    } catch (const std::exception& e) {
      return deviceError(id_, "exception", id_ + ": " + op + " failed: " + e.what());
    }
  }();
  if (!st) {
    Error e = std::move(st).error();
    if (e.code == ErrorCode::InvalidParams) return e;  // a bad request, not a device fault
    if (e.device.empty()) e.device = id_;
    if (e.code != ErrorCode::DeviceFault) e.code = ErrorCode::DeviceFault;
    counters_.add(std::string(op) + "_failures");
    // An error that names another device (a software trigger whose camera
    // is gone) is that device's fault: this one's state stays as it was.
    if (e.device != id_ && !backendBase().disconnected()) return e;
    const bool lost = backendBase().disconnected() || e.reason == "disconnected";
    setState(lost ? DeviceState::Disconnected : DeviceState::Fault, e.message);
    return e;
  }
  if (s != DeviceState::Ok && !backendBase().disconnected()) setState(DeviceState::Ok, "recovered");
  return {};
}

nlohmann::json Device::describe() const {
  nlohmann::json counters = counters_.toJson();
  nlohmann::json info;
  {
    std::lock_guard<PiMutex> g(call_mutex_);
    const nlohmann::json extra = backendBase().counters();  // range-for would not keep a temporary alive
    for (const auto& [k, v] : extra.items()) counters[k] = v;
    info = backendBase().info();
  }
  info["latency_ms"] = nsToMs(timing_.latency_ns);
  info["timeout_ms"] = nsToMs(timing_.timeout_ns);
  return {{"id", id_}, {"kind", toString(kind_)}, {"backend", backend_name_},
          {"state", state() == DeviceState::Closed ? std::string("disconnected") : toString(state())},
          {"info", info}, {"counters", counters}};
}

}  // namespace polarig::drivers
