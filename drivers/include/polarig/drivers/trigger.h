// Trigger output role: one pulse that starts every camera's exposure.
// Thread-safety: thread-safe.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "polarig/drivers/device.h"

namespace polarig::drivers {

// One camera's exposure-active signal as read back by the trigger hardware.
struct ExposureEdge {
  std::string line;      // the input's name in the rig config (usually the camera id)
  TimeNs rising_ns = 0;  // host monotonic time of the edge
};

class TriggerBackend : public BackendBase {
 public:
  // Emits one pulse now; returns the host monotonic time it went out.
  virtual Result<TimeNs> fire() = 0;
  // Exposure confirmation: the rising edges seen on the cameras'
  // exposure-active lines for the pulse fired at `fired_ns`, waiting until
  // `deadline_ns` at most. Back ends with no such inputs return an empty list.
  virtual Result<std::vector<ExposureEdge>> exposureEdges(TimeNs fired_ns, TimeNs deadline_ns);
};

class TriggerOutput final : public Device {
 public:
  TriggerOutput(std::string id, std::string backend_name, DeviceTiming timing,
                std::unique_ptr<TriggerBackend> backend);
  Result<TimeNs> fire();
  Result<std::vector<ExposureEdge>> exposureEdges(TimeNs fired_ns, TimeNs deadline_ns);

 protected:
  BackendBase& backendBase() override { return *backend_; }
  const BackendBase& backendBase() const override { return *backend_; }

 private:
  std::unique_ptr<TriggerBackend> backend_;
};

}  // namespace polarig::drivers
