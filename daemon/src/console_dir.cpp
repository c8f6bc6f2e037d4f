#include "console_dir.h"

#include <system_error>

namespace polarig::daemon {

std::filesystem::path defaultConsoleDir() {
  namespace fs = std::filesystem;
  std::error_code ec;
  const fs::path exe = fs::read_symlink("/proc/self/exe", ec);
  if (!ec) {
    const fs::path installed = exe.parent_path().parent_path() / POLARIG_CONSOLE_INSTALL_SUBDIR;
    if (fs::is_directory(installed, ec)) return installed;
  }
  return POLARIG_CONSOLE_SOURCE_DIR;
}

}  // namespace polarig::daemon
