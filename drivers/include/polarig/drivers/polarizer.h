// Polarizer role: switches between cross and parallel and reports when it is
// in position. Thread-safety: thread-safe.
#pragma once

#include <memory>

#include "polarig/common/pattern.h"
#include "polarig/drivers/device.h"

namespace polarig::drivers {

struct PolarizerReading {
  Polarization target = Polarization::Cross;
  bool in_position = false;
};

class PolarizerBackend : public BackendBase {
 public:
  // Starts moving; returns once the command is accepted.
  virtual Status moveTo(Polarization target) = 0;
  virtual Result<PolarizerReading> read() = 0;
};

class Polarizer final : public Device {
 public:
  Polarizer(std::string id, std::string backend_name, DeviceTiming timing,
            std::unique_ptr<PolarizerBackend> backend);

  Status moveTo(Polarization target);
  Result<PolarizerReading> read();
  // The state last commanded (the planner starts a take from it).
  Polarization commanded() const { return commanded_.load(); }

 protected:
  BackendBase& backendBase() override { return *backend_; }
  const BackendBase& backendBase() const override { return *backend_; }

 private:
  std::unique_ptr<PolarizerBackend> backend_;
  std::atomic<Polarization> commanded_{Polarization::Cross};
};

}  // namespace polarig::drivers
