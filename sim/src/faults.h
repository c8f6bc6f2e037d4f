// Fault injection shared by the sim back ends: armed counts per fault name
// (from params.faults and from injectFault), a disconnected flag, and the
// counting of every fault that takes effect. Thread-safety: thread-safe.
#pragma once

#include <algorithm>
#include <map>
#include <mutex>
#include <set>
#include <string>

#include <nlohmann/json.hpp>

#include "polarig/common/clock.h"
#include "polarig/common/pi_mutex.h"
#include "polarig/common/result.h"
#include "polarig/drivers/device.h"

namespace polarig::sim {

class FaultSet {
 public:
  FaultSet(std::string device_id, std::string kind, std::set<std::string> allowed,
           drivers::Counters& counters)
      : id_(std::move(device_id)), kind_(std::move(kind)), allowed_(std::move(allowed)),
        counters_(counters) {}

  // "disconnect", "reconnect" and "clear" (disarm all, reconnect) ignore the count; "outage" is a
  // disconnect that ends by itself after `count` ms (a camera power-cycled: nothing calls recover());
  // for the others the count is the number of operations affected (0 disarms).
  Status arm(const std::string& fault, int count) {
    if (fault != "disconnect" && fault != "reconnect" && fault != "clear" && fault != "outage" &&
        !allowed_.count(fault))
      return paramError("fault", "unknown_fault",
                        "fault " + fault + " does not apply to a " + kind_);
    if (count < 0) return paramError("count", "bad_count", "fault count must be >= 0");
    std::lock_guard<PiMutex> g(mutex_);
    if (fault == "disconnect") {
      if (!disconnected_) applied("disconnect");
      disconnected_ = true;
    } else if (fault == "reconnect") {
      if (disconnected_ || inOutage()) applied("reconnect");
      disconnected_ = false;
      outage_until_ns_ = 0;
    } else if (fault == "clear") {  // back to healthy: nothing armed, link up
      armed_.clear();
      disconnected_ = false;
      outage_until_ns_ = 0;
    } else if (fault == "outage") {
      if (count > 0) applied("outage");
      outage_until_ns_ = count > 0 ? SteadyClock::instance().now() + count * kMillisecond : 0;
    } else {
      armed_[fault] = count;
    }
    return {};
  }

  // Arms every entry of a params.faults object; errors name the field.
  Status armFromConfig(const nlohmann::json& params, const std::string& where) {
    if (!params.is_object() || !params.contains("faults")) return {};
    const auto& f = params.at("faults");
    if (!f.is_object())
      return paramError(where + ".params.faults", "bad_type", where + ": faults must be an object");
    for (const auto& [name, value] : f.items()) {
      int count = 1;
      if (value.is_number_integer()) count = value.get<int>();
      else if (value.is_boolean()) count = value.get<bool>() ? 1 : 0;
      else
        return paramError(where + ".params.faults." + name, "bad_type",
                          where + ": fault " + name + " needs a count");
      if (name == "disconnect" && count == 0) continue;
      Status st = arm(name, count);
      if (!st) {
        Error e = std::move(st).error();
        e.field = where + ".params.faults." + name;
        e.message = where + ": " + e.message;
        return e;
      }
    }
    return {};
  }

  // True (and one fewer armed) when `fault` applies to this operation.
  bool consume(const std::string& fault) {
    std::lock_guard<PiMutex> g(mutex_);
    auto it = armed_.find(fault);
    if (it == armed_.end() || it->second <= 0) return false;
    --it->second;
    applied(fault);
    return true;
  }

  bool disconnected() const {
    std::lock_guard<PiMutex> g(mutex_);
    return disconnected_ || inOutage();
  }

  Error disconnectedError(const std::string& op) const {
    return deviceError(id_, "disconnected", id_ + ": link lost (simulated disconnect) during " + op);
  }

  nlohmann::json armedJson() const {
    std::lock_guard<PiMutex> g(mutex_);
    nlohmann::json j = nlohmann::json::object();
    for (const auto& [k, v] : armed_)
      if (v > 0) j[k] = v;
    if (disconnected_) j["disconnect"] = true;
    if (inOutage()) j["outage_ms"] = (outage_until_ns_ - SteadyClock::instance().now()) / kMillisecond;
    return j;
  }

 private:
  bool inOutage() const { return outage_until_ns_ > 0 && SteadyClock::instance().now() < outage_until_ns_; }

  void applied(const std::string& fault) {
    counters_.add("faults_applied");
    counters_.add("faults_applied_" + fault);
  }

  std::string id_;
  std::string kind_;
  std::set<std::string> allowed_;
  drivers::Counters& counters_;
  mutable PiMutex mutex_;  // consulted by the take thread at every device call
  std::map<std::string, int> armed_;
  bool disconnected_ = false;
  TimeNs outage_until_ns_ = 0;  // SteadyClock; 0: none
};

}  // namespace polarig::sim
