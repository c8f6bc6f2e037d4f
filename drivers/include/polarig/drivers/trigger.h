// Trigger output role: one pulse that starts every camera's exposure.
// Thread-safety: thread-safe.
#pragma once

#include <memory>

#include "polarig/drivers/device.h"

namespace polarig::drivers {

class TriggerBackend : public BackendBase {
 public:
  // Emits one pulse now; returns the host monotonic time it went out.
  virtual Result<TimeNs> fire() = 0;
};

class TriggerOutput final : public Device {
 public:
  TriggerOutput(std::string id, std::string backend_name, DeviceTiming timing,
                std::unique_ptr<TriggerBackend> backend);
  Result<TimeNs> fire();

 protected:
  BackendBase& backendBase() override { return *backend_; }
  const BackendBase& backendBase() const override { return *backend_; }

 private:
  std::unique_ptr<TriggerBackend> backend_;
};

}  // namespace polarig::drivers
