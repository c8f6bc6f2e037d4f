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

  // Hardware sequencing: a controller that holds a table of patterns and
  // advances one entry on each trigger pulse, so that a take needs no light
  // command between shots. Back ends without it keep these defaults.
  virtual bool canSequence() const { return false; }
  // Stores the take's table and arms the controller at entry 0.
  virtual Status uploadTable(const std::vector<std::vector<float>>& table);
  // Re-arms the controller so that the next pulse shows `entry` (a retried shot).
  virtual Status selectEntry(std::size_t entry);
  // The table entry that was live at the most recent trigger pulse.
  virtual Result<std::size_t> liveEntry();
};

class Light final : public Device {
 public:
  Light(std::string id, std::string backend_name, DeviceTiming timing,
        std::unique_ptr<LightBackend> backend, std::vector<Vec3> leds);

  Status setPattern(const Pattern& pattern);
  Status safe() { return setPattern(Pattern::dark()); }
  bool canSequence() const;
  Status uploadTable(const std::vector<Pattern>& patterns);
  Status selectEntry(std::size_t entry);
  Result<std::size_t> liveEntry();
  const std::vector<Vec3>& leds() const { return leds_; }

 protected:
  BackendBase& backendBase() override { return *backend_; }
  const BackendBase& backendBase() const override { return *backend_; }

 private:
  std::unique_ptr<LightBackend> backend_;
  std::vector<Vec3> leds_;
};

}  // namespace polarig::drivers
