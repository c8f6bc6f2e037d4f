// Where the operator console's static files are when the rig config does not
// say (server.console_dir): <prefix>/share/polarig/console next to an
// installed polarigd, else the source tree's console/ (a build tree).
// Thread-safety: reentrant.
#pragma once

#include <filesystem>

namespace polarig::daemon {

std::filesystem::path defaultConsoleDir();

}  // namespace polarig::daemon
