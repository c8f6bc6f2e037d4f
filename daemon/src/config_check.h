// `polarigd --check-config FILE`: whether polarigd would accept a rig config,
// decided without opening a device, starting a simulated peer or writing
// anything: the file's schema, the frame format, and every device's params
// through its back end's factory (the same checks start-up makes before it
// opens the devices). systemd's ExecStartPre and a config editor use it.
// Thread-safety: reentrant.
#pragma once

#include <ostream>
#include <string>

namespace polarig::daemon {

// Prints "FILE: ok: rig NAME, N devices (...)" to `out` and returns 0, or
// "polarigd: bad config: ..." naming the file and field to `err` and returns 2.
int checkConfigFile(const std::string& path, std::ostream& out, std::ostream& err);

}  // namespace polarig::daemon
