// Simulated back ends for every device role, sharing one simulated world so
// that a camera exposes under the state the simulated lights and polarizer are
// really in at that instant. Chosen per device by "backend": "sim".
#pragma once

#include <memory>

#include <nlohmann/json.hpp>

#include "polarig/common/clock.h"
#include "polarig/drivers/registry.h"

namespace polarig::sim {

class World;

// Creates the shared world (its options: the rig config's "sim" object) and
// registers the "sim" back end of each role in `registry`.
std::shared_ptr<World> registerBackends(drivers::BackendRegistry& registry, Clock& clock,
                                        const std::vector<Vec3>& leds,
                                        const nlohmann::json& options);

}  // namespace polarig::sim
