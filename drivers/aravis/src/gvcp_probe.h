// Is a GigE Vision device still there? One GVCP READREG of its heartbeat
// register from our own UDP socket, with our own short timeout. Aravis's
// GVCP retries take ~2.5 s (5 x 500 ms, not tunable in 0.8.26) to fail;
// a device answers reads from any application (GigE Vision grants read
// access to monitors), so any answer, even "access denied", means alive.
// Thread-safety: thread-bound (one owner; the watchdog or recover()).
#pragma once

#include <cstdint>
#include <string>

namespace polarig::drivers::aravis {

class GvcpProbe {
 public:
  GvcpProbe() = default;
  ~GvcpProbe();
  GvcpProbe(const GvcpProbe&) = delete;
  GvcpProbe& operator=(const GvcpProbe&) = delete;

  // False when `ipv4` is not a dotted IPv4 address (nothing to probe).
  bool setTarget(const std::string& ipv4);
  bool hasTarget() const { return has_target_; }
  const std::string& target() const { return target_; }
  // Up to `tries` requests, each waiting `timeout_ms` for its answer.
  bool alive(int timeout_ms, int tries);

 private:
  int fd_ = -1;
  bool has_target_ = false;
  std::string target_;
  std::uint32_t addr_ = 0;  // network order
  std::uint16_t req_id_ = 0x8000;
};

}  // namespace polarig::drivers::aravis
