#include "polarig/drivers/gpio/backends.h"

#include <cstring>

namespace polarig::drivers {

void registerGpioBackends(BackendRegistry& registry) {
  registry.addTrigger("gpio", [](const DeviceConfig& c) {
    return gpio::makeGpioTrigger(c, gpio::makeLibgpiodLines());
  });
  registry.addPolarizer("gpio-lc", [](const DeviceConfig& c) {
    return gpio::makeGpioLcPolarizer(c, gpio::makeLibgpiodLines());
  });
}

nlohmann::json gpio::probeGpio(GpioLines& lines) {
  std::vector<GpioChipInfo> chips;
  nlohmann::json out = nlohmann::json::array();
  const int rc = lines.listChips(chips);
  if (rc < 0) {
    // Said, not hidden: an unreadable /dev is different from no chips.
    out.push_back({{"error", std::string("cannot list GPIO chips: ") + std::strerror(-rc)}});
    return out;
  }
  for (const GpioChipInfo& c : chips) {
    nlohmann::json ls = nlohmann::json::array();
    for (const GpioLineInfo& l : c.lines)
      ls.push_back({{"offset", l.offset},
                    {"name", l.name},
                    {"consumer", l.consumer},
                    {"used", l.used},
                    {"direction", l.output ? "output" : "input"},
                    {"active_low", l.active_low}});
    out.push_back({{"name", c.name},
                   {"label", c.label},
                   {"path", c.path},
                   {"num_lines", c.num_lines},
                   {"lines", ls}});
  }
  return out;
}

nlohmann::json probeGpio() {
  auto lines = gpio::makeLibgpiodLines();
  return gpio::probeGpio(*lines);
}

}  // namespace polarig::drivers
