// Simulated protocol peers on the shared sim World, started by polarigd from
// the rig config's "sim": {"peers": {...}} (docs/config.md, "sim.peers"):
//   "modbus": [{"transport": "tcp", "address": "127.0.0.1", "port": 15020,
//               "unit": 1, "settle_ms": 1, "switch_ms": 20, "advance_delay_ms": 6},
//              {"transport": "rtu", "tty": "/tmp/ptyA", "baud": 115200, ...}]
//   "gige":   [{"device": "cam0", "address": "127.0.0.2", "serial": "CAM0",
//               "params": {<sim camera params: exposure_ms, readout_ms, ...>}}]
// A Modbus peer is a simulated light/polarizer/strobe controller (sim/modbus)
// whose registers act on the World; a GigE peer is a simulated GigE Vision
// camera (sim/gige) rendering the World with the calibration of the rig
// config device it names. Devices with backend "modbus" or "aravis" pointed
// at them drive the same simulated head the "sim" devices see.
// Thread-safety: thread-bound (start and destroy from one thread).
#pragma once

#include <memory>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"
#include "polarig/drivers/registry.h"
#include "polarig/sim/world.h"

namespace polarig::sim {

class Peers {
 public:
  // Starts every peer "sim.peers" names; none: an empty set. Errors name the
  // field ("sim.peers.modbus[0].port: ...").
  static Result<std::unique_ptr<Peers>> start(std::shared_ptr<World> world, const nlohmann::json& sim_options,
                                              const std::vector<drivers::DeviceConfig>& devices);
  ~Peers();
  Peers(const Peers&) = delete;
  Peers& operator=(const Peers&) = delete;

  std::size_t size() const { return peers_.size(); }
  // Ground truth of the simulated GigE cameras for a take (truth/<device>/...).
  std::vector<drivers::Attachment> takeAttachments();
  // [{kind, endpoint, counters}] for logs and rig.status.
  nlohmann::json describe() const;

 private:
  Peers() = default;
  struct Peer;
  std::vector<std::unique_ptr<Peer>> peers_;
};

}  // namespace polarig::sim
