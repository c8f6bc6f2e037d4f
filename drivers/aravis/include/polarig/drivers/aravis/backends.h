// Aravis back ends (GigE Vision and USB3 Vision cameras through libaravis 0.8):
//   camera  "aravis"           one camera, triggered by line, software or action
//   trigger "aravis-software"  software-trigger register write on open aravis cameras
//   trigger "aravis-action"    a GigE Vision action command (UDP, GVCP ACTION_CMD)
// docs/backends/aravis.md describes the params, counters and policies.
#pragma once

#include <mutex>

#include "polarig/drivers/registry.h"

namespace polarig::drivers {

// The daemon's entry point, as for every hardware back end.
void registerAravisBackends(BackendRegistry& registry);

// Aravis's device list (arv_update_device_list, arv_get_device_*) and
// arv_camera_new are not thread-safe (AravisProject/aravis#164): every caller
// in the process (camera open/recover, devices.probe) holds this.
std::mutex& aravisDiscoveryMutex();

}  // namespace polarig::drivers
