// Back ends by name. The daemon registers every back end explicitly at start-up
// (static registrars are dropped by the linker from static libraries); the rig
// config then picks one per device with its "backend" field.
// Thread-safety: thread-bound (filled at start-up, then only read).
#pragma once

#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/drivers/camera.h"
#include "polarig/drivers/light.h"
#include "polarig/drivers/polarizer.h"
#include "polarig/drivers/trigger.h"

namespace polarig::drivers {

// One device entry of the rig config, already checked for shape.
struct DeviceConfig {
  std::string id;
  DeviceKind kind = DeviceKind::Camera;
  std::string backend;
  nlohmann::json params = nlohmann::json::object();  // back-end specific
  DeviceTiming timing;
  CameraCalibration calibration;  // cameras only
  std::size_t pool_frames = 8;    // cameras only
  std::string where;              // "rig.json: devices[2]" for error messages
};

// InvalidParams naming the first key of `c.params` not in `known`
// ("rig.json: devices[3].params.pulse_width_ms: unknown parameter"), so a typo
// never silently leaves a default in place; "bad_type" when params is not an
// object. Back-end factories call it first.
Status checkKnownParams(const DeviceConfig& c, std::initializer_list<const char*> known);
// The same for any config object: InvalidParams "unknown_field" naming
// `where.<key>` for the first key not in `known` (`what` ends the message's
// first part, e.g. " for backend \"gpio\"").
Status checkKnownKeys(const nlohmann::json& obj, const std::string& where, std::initializer_list<const char*> known,
                      const std::string& what = "");

template <typename Backend>
using Factory = std::function<Result<std::unique_ptr<Backend>>(const DeviceConfig&)>;

class BackendRegistry {
 public:
  void addCamera(const std::string& name, Factory<CameraBackend> f) { cameras_[name] = std::move(f); }
  void addLight(const std::string& name, Factory<LightBackend> f) { lights_[name] = std::move(f); }
  void addPolarizer(const std::string& name, Factory<PolarizerBackend> f) { polarizers_[name] = std::move(f); }
  void addTrigger(const std::string& name, Factory<TriggerBackend> f) { triggers_[name] = std::move(f); }

  Result<std::unique_ptr<CameraBackend>> makeCamera(const DeviceConfig& c) const { return make(cameras_, c); }
  Result<std::unique_ptr<LightBackend>> makeLight(const DeviceConfig& c) const { return make(lights_, c); }
  Result<std::unique_ptr<PolarizerBackend>> makePolarizer(const DeviceConfig& c) const { return make(polarizers_, c); }
  Result<std::unique_ptr<TriggerBackend>> makeTrigger(const DeviceConfig& c) const { return make(triggers_, c); }

  std::vector<std::string> names(DeviceKind kind) const;

 private:
  template <typename Backend>
  static Result<std::unique_ptr<Backend>> make(const std::map<std::string, Factory<Backend>>& m,
                                               const DeviceConfig& c) {
    auto it = m.find(c.backend);
    if (it == m.end()) {
      Error e = paramError(c.where + ".backend", "unknown_backend",
                           c.where + ": unknown backend \"" + c.backend + "\" for a " +
                               toString(c.kind));
      return e;
    }
    return it->second(c);
  }
  std::map<std::string, Factory<CameraBackend>> cameras_;
  std::map<std::string, Factory<LightBackend>> lights_;
  std::map<std::string, Factory<PolarizerBackend>> polarizers_;
  std::map<std::string, Factory<TriggerBackend>> triggers_;
};

// The rig's devices, built from config through a registry. Owns them.
class Rig {
 public:
  static Result<std::unique_ptr<Rig>> build(const std::vector<DeviceConfig>& devices,
                                            const std::vector<Vec3>& leds,
                                            const BackendRegistry& registry);
  Status openAll();
  void closeAll();

  std::vector<Camera*> cameras() const;
  Light& light() const { return *light_; }
  Polarizer& polarizer() const { return *polarizer_; }
  TriggerOutput& trigger() const { return *trigger_; }
  const std::vector<Vec3>& leds() const { return leds_; }
  Device* find(const std::string& id) const;
  std::vector<Device*> all() const;
  bool allSimulated() const;

 private:
  std::vector<std::unique_ptr<Camera>> cameras_;
  std::unique_ptr<Light> light_;
  std::unique_ptr<Polarizer> polarizer_;
  std::unique_ptr<TriggerOutput> trigger_;
  std::vector<Vec3> leds_;
};

}  // namespace polarig::drivers
