#include "config_check.h"

#include "hardware.h"
#include "polarig/common/clock.h"
#include "polarig/config/rig_config.h"
#include "polarig/protocol/tokens.h"
#include "polarig/sim/backends.h"
#include "polarig/storage/frame_writer.h"

namespace polarig::daemon {

int checkConfigFile(const std::string& path, std::ostream& out, std::ostream& err) {
  auto bad = [&](const std::string& why) {
    err << "polarigd: bad config: " << why << "\n";
    return 2;
  };
  config::RigConfig cfg;
  try {
    cfg = config::loadRigFile(path);
  } catch (const std::exception& e) {
    return bad(e.what());
  }
  if (auto format = storage::parseFrameFormat(cfg.storage.frame_format); !format)
    return bad(cfg.source + ": " + format.error().message);
  // The listeners' tokens, as polarigd would check them at start.
  if ((cfg.server.tcp || cfg.server.http) && cfg.auth.tokens_file.empty())
    return bad(cfg.source + ": " + (cfg.server.tcp ? "server.tcp" : "server.http") +
               " needs auth.tokens_file: without tokens nobody could log in");
  if (!cfg.auth.tokens_file.empty())
    if (auto tokens = protocol::Tokens::load(cfg.auth.tokens_file); !tokens)
      return bad("auth.tokens_file: " + tokens.error().message);
  // Factories only: a back end connects in open(), which this never calls.
  drivers::BackendRegistry registry;
  auto world = sim::registerBackends(registry, SteadyClock::instance(), cfg.leds, cfg.sim);
  registerHardwareBackends(registry);
  auto rig = drivers::Rig::build(cfg.devices, cfg.leds, registry);
  if (!rig) return bad(rig.error().message);
  std::size_t simulated = 0;
  for (const auto& d : cfg.devices) simulated += d.backend == "sim" ? 1 : 0;
  out << cfg.source << ": ok: rig \"" << cfg.name << "\", " << cfg.devices.size() << " devices ("
      << rig.value()->cameras().size() << " cameras, " << simulated << " simulated), storage "
      << cfg.storage.root.string() << "\n";
  return 0;
}

}  // namespace polarig::daemon
