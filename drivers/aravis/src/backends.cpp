// Registration of the aravis back ends, and the two trigger back ends.
#include "polarig/drivers/aravis/backends.h"

#include <arv.h>

#include <memory>
#include <optional>
#include <vector>

#include "polarig/drivers/aravis/action.h"
#include "polarig/drivers/aravis/camera.h"

namespace polarig::drivers::aravis {
namespace {

// Fires the software trigger of each listed open aravis camera, in order.
// The pulse time is the host time before the first register write; the
// cameras after it trigger later by about one GVCP write each (~0.1 ms).
class SoftwareTrigger final : public TriggerBackend {
 public:
  SoftwareTrigger(std::string id, SoftwareTriggerParams p) : id_(std::move(id)), params_(std::move(p)) {}
  Status open() override { return {}; }
  void close() override {}
  nlohmann::json info() const override {
    return {{"model", "Aravis software trigger"}, {"cameras", params_.cameras}};
  }
  nlohmann::json counters() const override { return counters_.toJson(); }
  // All writes are handed over first, then awaited: the cameras write at
  // once (one GVCP round trip for all, not one each), and a camera that is
  // gone is named in the error (reason `disconnected`, device = the camera)
  // after one link check instead of stalling the take in Aravis's retries.
  Result<TimeNs> fire() override {
    std::optional<Error> failure;
    const auto fail = [&](const std::string& cam, Error e) {
      if (failure) return;
      e.message = id_ + ": cannot trigger " + cam + ": " + e.message;
      if (e.device.empty()) e.device = cam;
      failure = std::move(e);
    };
    std::vector<const std::string*> begun;
    for (const auto& cam : params_.cameras) {
      Status st = withOpenCamera(cam, [&](AravisCamera& c) { return c.beginSoftwareTrigger(); });
      if (!st) {
        fail(cam, std::move(st).error());
        break;
      }
      begun.push_back(&cam);
    }
    TimeNs first = 0;
    for (const std::string* cam : begun) {  // every begun write is awaited, even after a failure
      TimeNs t = 0;
      Status st = withOpenCamera(*cam, [&](AravisCamera& c) -> Status {
        auto r = c.awaitSoftwareTrigger();
        if (!r) return std::move(r).error();
        t = r.value();
        return {};
      });
      if (!st) fail(*cam, std::move(st).error());
      else if (first == 0 || t < first) first = t;
    }
    if (failure) {
      counters_.add("fire_failures");
      return std::move(*failure);
    }
    counters_.add("pulses");
    return first;
  }

 private:
  std::string id_;
  SoftwareTriggerParams params_;
  Counters counters_;
};

class ActionTrigger final : public TriggerBackend {
 public:
  ActionTrigger(std::string id, ActionTriggerParams p) : id_(std::move(id)), params_(p), sender_(std::move(p)) {}
  Status open() override { return sender_.open(id_); }
  void close() override { sender_.close(); }
  nlohmann::json info() const override {
    return {{"model", "GigE Vision action command"},
            {"device_key", params_.keys.device_key},
            {"group_key", params_.keys.group_key},
            {"group_mask", params_.keys.group_mask},
            {"destinations", params_.destinations},
            {"port", params_.port},
            {"ack", params_.ack}};
  }
  nlohmann::json counters() const override {
    nlohmann::json j = counters_.toJson();
    j["acks_missing"] = sender_.acksMissing();
    return j;
  }
  Result<TimeNs> fire() override {
    auto r = sender_.fire(id_);
    counters_.add(r ? "pulses" : "fire_failures");
    return r;
  }

 private:
  std::string id_;
  ActionTriggerParams params_;
  ActionSender sender_;
  Counters counters_;
};

}  // namespace
}  // namespace polarig::drivers::aravis

namespace polarig::drivers {

std::mutex& aravisDiscoveryMutex() {
  static std::mutex m;
  return m;
}

void registerAravisBackends(BackendRegistry& registry) {
  using namespace aravis;
  registry.addCamera("aravis", [](const DeviceConfig& c) -> Result<std::unique_ptr<CameraBackend>> {
    auto p = parseCameraParams(c);
    if (!p) return std::move(p).error();
    return std::unique_ptr<CameraBackend>(std::make_unique<AravisCamera>(c.id, std::move(p).value(), c.calibration));
  });
  registry.addTrigger("aravis-software", [](const DeviceConfig& c) -> Result<std::unique_ptr<TriggerBackend>> {
    auto p = parseSoftwareTriggerParams(c);
    if (!p) return std::move(p).error();
    return std::unique_ptr<TriggerBackend>(std::make_unique<SoftwareTrigger>(c.id, std::move(p).value()));
  });
  registry.addTrigger("aravis-action", [](const DeviceConfig& c) -> Result<std::unique_ptr<TriggerBackend>> {
    auto p = parseActionTriggerParams(c);
    if (!p) return std::move(p).error();
    return std::unique_ptr<TriggerBackend>(std::make_unique<ActionTrigger>(c.id, std::move(p).value()));
  });
}

}  // namespace polarig::drivers
