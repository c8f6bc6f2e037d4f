// The JSON files compiled into the binary (see config/embed.cmake).
#pragma once

#include <string_view>
#include <vector>

namespace polarig::config {

struct EmbeddedFile {
  std::string_view name;  // file name, e.g. "rig.sim.json"
  std::string_view text;
};

const std::vector<EmbeddedFile>& embeddedFiles();

}  // namespace polarig::config
