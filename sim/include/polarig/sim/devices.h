// Factories of the sim back ends, one per role. registerBackends (backends.h)
// uses them; the simulated protocol peers (sim/gige, sim/modbus) reuse them.
#pragma once

#include <memory>

#include "polarig/drivers/registry.h"
#include "polarig/sim/world.h"

namespace polarig::sim {

Result<std::unique_ptr<drivers::CameraBackend>> makeSimCamera(std::shared_ptr<World> world,
                                                               const drivers::DeviceConfig& c);
Result<std::unique_ptr<drivers::LightBackend>> makeSimLight(std::shared_ptr<World> world,
                                                             const drivers::DeviceConfig& c);
Result<std::unique_ptr<drivers::PolarizerBackend>> makeSimPolarizer(
    std::shared_ptr<World> world, const drivers::DeviceConfig& c);
Result<std::unique_ptr<drivers::TriggerBackend>> makeSimTrigger(std::shared_ptr<World> world,
                                                                 const drivers::DeviceConfig& c);

}  // namespace polarig::sim
