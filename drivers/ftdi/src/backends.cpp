#include "polarig/drivers/ftdi/backends.h"

#include <cstdio>

namespace polarig::drivers {

namespace {
std::string hexId(unsigned v) {
  char b[8];
  std::snprintf(b, sizeof b, "0x%04x", v & 0xFFFFu);
  return b;
}
constexpr std::uint16_t kFtdiVendor = 0x0403;
}  // namespace

void registerFtdiBackends(BackendRegistry& registry) {
  registry.addTrigger("ftdi", [](const DeviceConfig& c) {
    return ftdi::makeFtdiTrigger(c, ftdi::makeLibusbBus());
  });
}

nlohmann::json ftdi::probeFtdi(UsbBus& bus) {
  nlohmann::json out = nlohmann::json::array();
  std::vector<UsbDeviceDesc> devs;
  const int rc = bus.list(kFtdiVendor, -1, devs);
  if (rc < 0) {
    // Said, not hidden: a failing libusb is different from no devices.
    out.push_back({{"error", "cannot list USB devices: " + usbErrorName(rc)}});
    return out;
  }
  for (const auto& d : devs) {
    nlohmann::json j = {{"vid", hexId(d.vid)},     {"pid", hexId(d.pid)}, {"serial", d.serial},
                        {"product", d.product},    {"bus", d.bus},        {"address", d.address},
                        {"port_path", d.port_path}};
    if (!d.serial_error.empty()) j["serial_error"] = d.serial_error;
    out.push_back(std::move(j));
  }
  return out;
}

nlohmann::json probeFtdi() {
  auto bus = ftdi::makeLibusbBus();
  return ftdi::probeFtdi(*bus);
}

}  // namespace polarig::drivers
