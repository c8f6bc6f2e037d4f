// The hardware back ends this build has, in one place: registration into the
// back-end registry and `devices.probe` (what answers on the network, the USB
// bus and the GPIO chips, against what the rig config expects). Each back end
// is compiled in when its library was found at configure time
// (POLARIG_HAVE_<NAME>); the rig config still picks one per device.
#pragma once

#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/drivers/registry.h"

namespace polarig::daemon {

// Registers every hardware back end built in (aravis, aravis-software,
// aravis-action, v4l2, v4l2_software, modbus, gpio, gpio-lc, ftdi).
void registerHardwareBackends(drivers::BackendRegistry& registry);

// The hardware back ends a registry holds (every name but "sim"), sorted.
std::vector<std::string> hardwareBackendNames(const drivers::BackendRegistry& registry);

// {found: {gige: [...], usb3vision: [...], v4l2: [...], gpio: [...], ftdi: [...]},
//  expected: [{id, kind, backend, wants, found, matched?, state?, problem?}],
//  differences: ["cam0 (aravis): no camera answers as 10.0.0.21", ...]}.
// Blocks for discovery (about 1 s); run it off the I/O thread.
nlohmann::json probeHardware(const std::vector<drivers::DeviceConfig>& expected, const drivers::Rig& rig,
                             const drivers::BackendRegistry& registry);

}  // namespace polarig::daemon
