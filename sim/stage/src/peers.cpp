#include "polarig/sim/stage/peers.h"

#include <string>

#include <spdlog/spdlog.h>

#ifdef POLARIG_HAVE_SIM_MODBUS
#include "polarig/sim/modbus/server.h"
#endif
#ifdef POLARIG_HAVE_SIM_GIGE
#include "polarig/sim/gige/fake_gige_camera.h"
#endif

namespace polarig::sim {

using nlohmann::json;

struct Peers::Peer {
  std::string kind;
  std::string endpoint;
#ifdef POLARIG_HAVE_SIM_MODBUS
  std::unique_ptr<modbus::ControllerServer> modbus;
#endif
#ifdef POLARIG_HAVE_SIM_GIGE
  std::unique_ptr<gige::FakeGigeCamera> camera;
#endif
  json counters() const {
#ifdef POLARIG_HAVE_SIM_MODBUS
    if (modbus) return modbus->counters();
#endif
#ifdef POLARIG_HAVE_SIM_GIGE
    if (camera) return camera->counters();
#endif
    return json::object();
  }
};

Peers::~Peers() = default;

namespace {

Error peerError(const std::string& field, const std::string& message) {
  return paramError("sim.peers." + field, "bad_config", "sim.peers." + field + ": " + message);
}

// A number in [lo, hi] or the default; errors name the field.
Result<double> number(const json& o, const std::string& where, const char* key, double dflt, double lo, double hi) {
  if (!o.contains(key)) return dflt;
  const json& v = o.at(key);
  if (!v.is_number() || v.get<double>() < lo || v.get<double>() > hi)
    return peerError(where + "." + key, "must be a number in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]");
  return v.get<double>();
}

// A string field or the default; errors name the field.
Result<std::string> text(const json& o, const std::string& where, const char* key, const std::string& dflt) {
  if (!o.contains(key)) return dflt;
  if (!o.at(key).is_string()) return peerError(where + "." + key, "must be a string");
  return o.at(key).get<std::string>();
}

}  // namespace

Result<std::unique_ptr<Peers>> Peers::start(std::shared_ptr<World> world, const json& sim_options,
                                            [[maybe_unused]] const std::vector<drivers::DeviceConfig>& devices) {
  std::unique_ptr<Peers> peers(new Peers());
  if (!sim_options.is_object() || !sim_options.contains("peers")) return peers;
  const json& spec = sim_options.at("peers");
  if (!spec.is_object()) return peerError("", "must be an object");
  if (Status st = drivers::checkKnownKeys(spec, "sim.peers", {"modbus", "gige"}); !st) return std::move(st).error();

  if (spec.contains("modbus")) {
    const json& list = spec.at("modbus");
    if (!list.is_array()) return peerError("modbus", "must be a list");
#ifndef POLARIG_HAVE_SIM_MODBUS
    if (!list.empty()) return peerError("modbus", "this build has no simulated Modbus controller (libmodbus missing)");
#else
    for (std::size_t i = 0; i < list.size(); ++i) {
      const std::string where = "modbus[" + std::to_string(i) + "]";
      const json& o = list[i];
      if (!o.is_object()) return peerError(where, "must be an object");
      if (Status st = drivers::checkKnownKeys(o, "sim.peers." + where,
                                              {"transport", "address", "port", "tty", "baud", "unit", "settle_ms",
                                               "switch_ms", "advance_delay_ms", "realtime_priority"});
          !st)
        return std::move(st).error();
      modbus::ServerOptions opt;
      auto unit = number(o, where, "unit", 1, 1, 247);
      auto settle = number(o, where, "settle_ms", 1, 0, 10'000);
      auto sw = number(o, where, "switch_ms", 20, 0, 10'000);
      auto adv = number(o, where, "advance_delay_ms", 20, 0, 6'000);
      for (auto* r : {&unit, &settle, &sw, &adv})
        if (!*r) return std::move(*r).error();
      opt.unit = static_cast<int>(*unit);
      opt.settle_ns = msToNs(*settle);
      opt.switch_ns = msToNs(*sw);
      opt.advance_delay_ns = msToNs(*adv);
      // The hosted controller stands in for dedicated hardware: as punctual
      // as the take thread (sequencer realtime_priority 20).
      auto prio = number(o, where, "realtime_priority", 20, 0, 99);
      if (!prio) return std::move(prio).error();
      opt.realtime_priority = static_cast<int>(*prio);
      auto transport_r = text(o, where, "transport", "tcp");
      if (!transport_r) return std::move(transport_r).error();
      const std::string transport = transport_r.value();
      Result<std::unique_ptr<modbus::ControllerServer>> server = peerError(where, "unreachable");
      std::string endpoint;
      if (transport == "tcp") {
        auto address_r = text(o, where, "address", "127.0.0.1");
        if (!address_r) return std::move(address_r).error();
        const std::string address = address_r.value();
        auto port = number(o, where, "port", 1502, 0, 65535);
        if (!port) return std::move(port).error();
        server = modbus::ControllerServer::startTcp(world, address, static_cast<int>(*port), opt);
        endpoint = "tcp://" + address + ":" + std::to_string(static_cast<int>(*port));
      } else if (transport == "rtu") {
        if (!o.contains("tty") || !o.at("tty").is_string()) return peerError(where + ".tty", "must name the tty");
        auto baud = number(o, where, "baud", 115200, 1200, 4'000'000);
        if (!baud) return std::move(baud).error();
        endpoint = o.at("tty").get<std::string>();
        server = modbus::ControllerServer::startRtu(world, endpoint, static_cast<int>(*baud), opt);
      } else {
        return peerError(where + ".transport", "must be \"tcp\" or \"rtu\"");
      }
      if (!server) return peerError(where, "cannot start: " + server.error().message);
      auto peer = std::make_unique<Peer>();
      peer->kind = "modbus";
      peer->endpoint = endpoint;
      peer->modbus = std::move(server).value();
      spdlog::info("sim: Modbus controller (unit {}) serving {}", opt.unit, endpoint);
      peers->peers_.push_back(std::move(peer));
    }
#endif
  }
  if (spec.contains("gige")) {
    const json& list = spec.at("gige");
    if (!list.is_array()) return peerError("gige", "must be a list");
#ifndef POLARIG_HAVE_SIM_GIGE
    if (!list.empty()) return peerError("gige", "this build has no simulated GigE Vision camera (Aravis missing)");
#else
    for (std::size_t i = 0; i < list.size(); ++i) {
      const std::string where = "gige[" + std::to_string(i) + "]";
      const json& o = list[i];
      if (!o.is_object()) return peerError(where, "must be an object");
      if (Status st = drivers::checkKnownKeys(o, "sim.peers." + where, {"device", "address", "serial", "params"}); !st)
        return std::move(st).error();
      if (!o.contains("device") || !o.at("device").is_string())
        return peerError(where + ".device", "must name the rig config camera whose calibration it renders");
      const std::string id = o.at("device").get<std::string>();
      const drivers::DeviceConfig* dev = nullptr;
      for (const auto& d : devices)
        if (d.id == id && d.kind == drivers::DeviceKind::Camera) dev = &d;
      if (!dev) return peerError(where + ".device", "no camera \"" + id + "\" in the rig config");
      gige::FakeGigeOptions opt;
      auto address = text(o, where, "address", "127.0.0.1");
      if (!address) return std::move(address).error();
      auto serial = text(o, where, "serial", "SIM-" + id);
      if (!serial) return std::move(serial).error();
      if (o.contains("params") && !o.at("params").is_object()) return peerError(where + ".params", "must be an object");
      opt.address = address.value();
      opt.serial = serial.value();
      opt.camera = *dev;
      opt.camera.id = id;  // its truth goes to truth/<device>/
      opt.camera.backend = "sim";
      opt.camera.params = o.value("params", json::object());
      opt.camera.where = "sim.peers." + where;
      auto cam = gige::FakeGigeCamera::create(world, opt);
      if (!cam) return peerError(where, "cannot start: " + cam.error().message);
      auto peer = std::make_unique<Peer>();
      peer->kind = "gige";
      peer->endpoint = opt.address + " (" + cam.value()->deviceId() + ")";
      peer->camera = std::move(cam).value();
      spdlog::info("sim: GigE Vision camera {} for {} on {}", peer->camera->deviceId(), id, opt.address);
      peers->peers_.push_back(std::move(peer));
    }
#endif
  }
  return peers;
}

std::vector<drivers::Attachment> Peers::takeAttachments() {
  std::vector<drivers::Attachment> out;
#ifdef POLARIG_HAVE_SIM_GIGE
  for (auto& p : peers_)
    if (p->camera)
      for (auto& a : p->camera->takeAttachments()) out.push_back(std::move(a));
#endif
  return out;
}

json Peers::describe() const {
  json out = json::array();
  for (const auto& p : peers_) out.push_back({{"kind", p->kind}, {"endpoint", p->endpoint}, {"counters", p->counters()}});
  return out;
}

}  // namespace polarig::sim
