// Fuzz target: the rig config parser (config::parseRig), on any bytes.
// Invariants: it returns a rig or throws ConfigError naming the file; nothing
// else escapes (an escaping nlohmann or std exception would reach main()'s
// generic handler with a message that names no field, or a thread with none).
// A rig it accepts has LEDs and only non-empty protocols, its default among them.
// The base directory holds one protocol file, so "protocols": ["extra.json"]
// in an input reaches the file-reading path.
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>

#include "fuzz_check.h"
#include "polarig/config/rig_config.h"

namespace {

namespace fs = std::filesystem;

const fs::path& baseDir() {
  static const fs::path& dir = [] () -> const fs::path& {
    const fs::path& d = polarig::fuzz::processTempDir("/tmp", "polarig-fuzz-rig");
    std::ofstream(d / "extra.json") << R"({"format": "polarig.protocol/1", "name": "extra",
      "shots": [{"pattern": "full", "polarization": "cross"}, {"pattern": "point:0", "polarization": "parallel"}]})";
    std::ofstream(d / "broken.json") << R"({"format": "polarig.protocol/1", "name": )";
    return d;
  }();
  return dir;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  using polarig::config::ConfigError;
  const std::string text(reinterpret_cast<const char*>(data), size);
  const std::string source = "fuzz-rig.json";
  try {
    const polarig::config::RigConfig rig = polarig::config::parseRig(text, source, baseDir());
    FUZZ_CHECK(rig.source == source);
    FUZZ_CHECK(!rig.leds.empty());
    FUZZ_CHECK(rig.protocols.count(rig.default_protocol) == 1);
    for (const auto& [name, protocol] : rig.protocols) FUZZ_CHECK(!protocol.shots.empty());
  } catch (const ConfigError& e) {
    // Every error names the file (the rig's, or the protocol file it read).
    FUZZ_CHECK(!e.file().empty());
    FUZZ_CHECK(!e.field().empty());
  }
  return 0;
}
