// Light controller role: shows a pattern on the LED sphere.
// Thread-safety: thread-safe.
#pragma once

#include <memory>
#include <vector>

#include "polarig/common/pattern.h"
#include "polarig/drivers/device.h"

namespace polarig::drivers {

class LightBackend : public BackendBase {
 public:
  // Starts showing `pattern` (per-LED `intensities`, one per LED of the rig).
  // Returns once the command is accepted; the light is settled
  // DeviceTiming::latency_ns later.
  virtual Status setPattern(const Pattern& pattern, const std::vector<float>& intensities) = 0;
};

class Light final : public Device {
 public:
  Light(std::string id, std::string backend_name, DeviceTiming timing,
        std::unique_ptr<LightBackend> backend, std::vector<Vec3> leds);

  Status setPattern(const Pattern& pattern);
  Status safe() { return setPattern(Pattern::dark()); }
  const std::vector<Vec3>& leds() const { return leds_; }

 protected:
  BackendBase& backendBase() override { return *backend_; }
  const BackendBase& backendBase() const override { return *backend_; }

 private:
  std::unique_ptr<LightBackend> backend_;
  std::vector<Vec3> leds_;
};

}  // namespace polarig::drivers
