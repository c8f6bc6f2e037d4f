#include "polarig/sim/backends.h"

#include "polarig/sim/world.h"
#include "polarig/sim/devices.h"

namespace polarig::sim {

std::shared_ptr<World> registerBackends(drivers::BackendRegistry& registry, Clock& clock,
                                        const std::vector<Vec3>& leds,
                                        const nlohmann::json& options) {
  auto world = std::make_shared<World>(clock, leds, options);
  // Each factory holds the world, so it lives as long as any sim back end.
  registry.addCamera("sim", [world](const drivers::DeviceConfig& c) { return makeSimCamera(world, c); });
  registry.addLight("sim", [world](const drivers::DeviceConfig& c) { return makeSimLight(world, c); });
  registry.addPolarizer("sim",
                        [world](const drivers::DeviceConfig& c) { return makeSimPolarizer(world, c); });
  registry.addTrigger("sim", [world](const drivers::DeviceConfig& c) { return makeSimTrigger(world, c); });
  return world;
}

}  // namespace polarig::sim
