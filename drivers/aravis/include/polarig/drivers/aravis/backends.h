// Aravis back ends (GigE Vision and USB3 Vision cameras through libaravis 0.8):
//   camera  "aravis"           one camera, triggered by line, software or action
//   trigger "aravis-software"  software-trigger register write on open aravis cameras
//   trigger "aravis-action"    a GigE Vision action command (UDP, GVCP ACTION_CMD)
// docs/backends/aravis.md describes the params, counters and policies.
#pragma once

#include "polarig/drivers/registry.h"

namespace polarig::drivers {

// The daemon's entry point, as for every hardware back end.
void registerAravisBackends(BackendRegistry& registry);

}  // namespace polarig::drivers
