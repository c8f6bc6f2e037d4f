#include "hardware.h"

#include <filesystem>
#include <set>

#ifdef POLARIG_HAVE_ARAVIS
#include <arv.h>

#include "polarig/drivers/aravis/backends.h"
#endif
#ifdef POLARIG_HAVE_V4L2
#include "polarig/drivers/v4l2/backends.h"
#endif
#ifdef POLARIG_HAVE_MODBUS
#include "polarig/drivers/modbus/backends.h"
#endif
#ifdef POLARIG_HAVE_GPIO
#include "polarig/drivers/gpio/backends.h"
#endif
#ifdef POLARIG_HAVE_FTDI
#include "polarig/drivers/ftdi/backends.h"
#endif

namespace polarig::daemon {

using nlohmann::json;

void registerHardwareBackends([[maybe_unused]] drivers::BackendRegistry& registry) {
#ifdef POLARIG_HAVE_ARAVIS
  drivers::registerAravisBackends(registry);
#endif
#ifdef POLARIG_HAVE_V4L2
  drivers::registerV4l2Backends(registry);
#endif
#ifdef POLARIG_HAVE_MODBUS
  drivers::registerModbusBackends(registry);
#endif
#ifdef POLARIG_HAVE_GPIO
  drivers::registerGpioBackends(registry);
#endif
#ifdef POLARIG_HAVE_FTDI
  drivers::registerFtdiBackends(registry);
#endif
}

std::vector<std::string> hardwareBackendNames(const drivers::BackendRegistry& registry) {
  std::set<std::string> names;
  for (auto kind : {drivers::DeviceKind::Camera, drivers::DeviceKind::Light, drivers::DeviceKind::Polarizer,
                    drivers::DeviceKind::Trigger})
    for (const std::string& n : registry.names(kind))
      if (n != "sim") names.insert(n);
  return {names.begin(), names.end()};
}

namespace {

// GigE Vision and USB3 Vision cameras Aravis discovers (GVCP broadcast on
// every interface, and the USB bus).
json discoverAravis() {
  json gige = json::array(), u3v = json::array();
#ifdef POLARIG_HAVE_ARAVIS
  auto str = [](const char* s) { return std::string(s ? s : ""); };
  std::lock_guard<std::mutex> discovery(drivers::aravisDiscoveryMutex());
  arv_update_device_list();
  for (unsigned i = 0; i < arv_get_n_devices(); ++i) {
    const std::string protocol = str(arv_get_device_protocol(i));
    json cam = {{"id", str(arv_get_device_id(i))},         {"physical_id", str(arv_get_device_physical_id(i))},
                {"address", str(arv_get_device_address(i))}, {"vendor", str(arv_get_device_vendor(i))},
                {"model", str(arv_get_device_model(i))},     {"serial", str(arv_get_device_serial_nbr(i))},
                {"protocol", protocol}};
    (protocol == "USB3Vision" ? u3v : gige).push_back(cam);
  }
#endif
  return {{"gige", gige}, {"usb3vision", u3v}};
}

std::string paramText(const json& params, const char* key) {
  auto it = params.find(key);
  if (it == params.end()) return {};
  if (it->is_string()) return it->get<std::string>();
  if (it->is_number_integer()) return std::to_string(it->get<long long>());
  return it->dump();
}

// Lower-case hex without leading zeros: "0x0403" and 1027 compare equal.
std::string normalisedId(const std::string& s) {
  if (s.empty()) return s;
  try {
    const unsigned long v = std::stoul(s, nullptr, s.rfind("0x", 0) == 0 || s.rfind("0X", 0) == 0 ? 16 : 10);
    char buf[16];
    std::snprintf(buf, sizeof buf, "0x%04lx", v);
    return buf;
  } catch (const std::exception&) {
    return s;
  }
}

// One expected device against what was found: sets found/matched/problem.
void matchDevice(const drivers::DeviceConfig& d, const json& found, json& entry) {
  const json& p = d.params;
  const std::string& b = d.backend;
  auto fail = [&](const std::string& problem) {
    entry["found"] = false;
    entry["problem"] = problem;
  };
  if (b == "aravis") {
    const std::string want = !paramText(p, "device").empty() ? paramText(p, "device") : paramText(p, "serial");
    entry["wants"] = want;
    for (const char* list : {"gige", "usb3vision"})
      for (const json& cam : found.at(list))
        for (const char* key : {"id", "address", "serial", "physical_id"})
          if (!want.empty() && cam.value(key, "") == want) {
            entry["found"] = true;
            entry["matched"] = cam;
            return;
          }
    return fail("no camera answers as \"" + want + "\"");
  }
  if (b == "v4l2") {
    const std::string want = paramText(p, "device");
    entry["wants"] = want;
    std::error_code ec;
    const std::string canonical = std::filesystem::weakly_canonical(want, ec).string();
    for (const json& dev : found.at("v4l2")) {
      const std::string path = dev.value("path", dev.value("device", ""));
      if (path == want || (!canonical.empty() && path == canonical)) {
        entry["found"] = true;
        entry["matched"] = dev;
        return;
      }
    }
    return fail("no V4L2 device at " + want);
  }
  if (b == "gpio" || b == "gpio-lc") {
    const std::string chip = paramText(p, "chip");
    const long line = p.value("line", -1L);
    entry["wants"] = {{"chip", chip}, {"line", line}};
    for (const json& c : found.at("gpio")) {
      if (c.value("name", "") != chip && c.value("path", "") != chip && c.value("label", "") != chip) continue;
      if (line >= c.value("num_lines", 0L)) return fail("chip " + chip + " has no line " + std::to_string(line));
      entry["found"] = true;
      entry["matched"] = {{"chip", c.value("name", "")}, {"label", c.value("label", "")}};
      return;
    }
    return fail("no GPIO chip " + chip);
  }
  if (b == "ftdi") {
    const std::string vid = normalisedId(paramText(p, "vid").empty() ? "0x0403" : paramText(p, "vid"));
    const std::string pid = normalisedId(paramText(p, "pid").empty() ? "0x6014" : paramText(p, "pid"));
    const std::string serial = paramText(p, "serial");
    entry["wants"] = {{"vid", vid}, {"pid", pid}, {"serial", serial}};
    for (const json& u : found.at("ftdi"))
      if (normalisedId(u.value("vid", "")) == vid && normalisedId(u.value("pid", "")) == pid &&
          (serial.empty() || u.value("serial", "") == serial)) {
        entry["found"] = true;
        entry["matched"] = u;
        return;
      }
    return fail("no FTDI device " + vid + ":" + pid + (serial.empty() ? "" : " serial " + serial));
  }
  entry["found"] = true;  // sim, or a back end without discovery (modbus: its link state says)
}

}  // namespace

json probeHardware(const std::vector<drivers::DeviceConfig>& expected, const drivers::Rig& rig,
                   const drivers::BackendRegistry& registry) {
  json found = discoverAravis();
  found["v4l2"] = json::array();
  found["gpio"] = json::array();
  found["ftdi"] = json::array();
#ifdef POLARIG_HAVE_V4L2
  found["v4l2"] = drivers::probeV4l2();
#endif
#ifdef POLARIG_HAVE_GPIO
  found["gpio"] = drivers::probeGpio();
#endif
#ifdef POLARIG_HAVE_FTDI
  found["ftdi"] = drivers::probeFtdi();
#endif

  json entries = json::array(), differences = json::array();
  std::set<std::string> matched_cameras;
  for (const drivers::DeviceConfig& d : expected) {
    json e = {{"id", d.id}, {"kind", drivers::toString(d.kind)}, {"backend", d.backend}};
    if (const drivers::Device* dev = rig.find(d.id)) e["state"] = drivers::toString(dev->state());
    matchDevice(d, found, e);
    if (d.backend == "modbus" || d.backend == "sim") {
      // No discovery: a Modbus unit is "answering" when its link is up.
      const std::string state = e.value("state", "");
      e["found"] = d.backend == "sim" || state == "ok" || state == "fault";
      if (!e["found"].get<bool>()) e["problem"] = "unit not answering (device " + state + ")";
    }
    // A device polarigd has open and working answers, whether or not
    // discovery saw it (GigE discovery does not reach every interface).
    if (!e.value("found", false) && e.value("state", "") == "ok") {
      e["found"] = true;
      e["note"] = "answering (open in polarigd); not seen by discovery: " + e.value("problem", std::string());
      e.erase("problem");
    }
    if (e.contains("matched") && e["matched"].contains("id")) matched_cameras.insert(e["matched"]["id"]);
    if (!e.value("found", false))
      differences.push_back(d.id + " (" + d.backend + "): " + e.value("problem", std::string("not found")));
    entries.push_back(e);
  }
  for (const char* list : {"gige", "usb3vision"})
    for (const json& cam : found.at(list))
      if (!matched_cameras.count(cam.value("id", "")))
        differences.push_back("camera " + cam.value("id", "") + " at " + cam.value("address", "") +
                              " answers but is not in the rig config");
  return {{"found", found}, {"expected", entries}, {"differences", differences},
          {"backends_built", hardwareBackendNames(registry)}};
}

}  // namespace polarig::daemon
