// GigE Vision action commands (GVCP ACTION_CMD, GigE Vision 2.0 §16.6):
// one UDP datagram that every camera whose device key matches, and whose
// group key and mask match, treats as a trigger at the same instant. Aravis
// 0.8.26 has no API for it, so it is sent here over a plain UDP socket.
// Thread-safety: ActionSender is thread-bound (one trigger device owns it).
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "polarig/common/clock.h"
#include "polarig/common/result.h"
#include "polarig/drivers/aravis/params.h"

namespace polarig::drivers::aravis {

constexpr std::uint16_t kGvcpActionCmd = 0x0100;
constexpr std::uint16_t kGvcpActionAck = 0x0101;

// The datagram: 8-byte GVCP header (0x42, flags, command, length, req_id),
// device key, group key, group mask, and an action time when scheduled.
std::vector<std::uint8_t> encodeActionCommand(const ActionKeys& keys, std::uint16_t req_id, bool ack_required,
                                              std::optional<std::uint64_t> action_time = std::nullopt);

class ActionSender {
 public:
  explicit ActionSender(ActionTriggerParams params);
  ~ActionSender();
  ActionSender(const ActionSender&) = delete;
  ActionSender& operator=(const ActionSender&) = delete;

  Status open(const std::string& device_id);
  void close();
  // Sends one action command to every destination; with ack, waits for one
  // ACTION_ACK per destination until the ack timeout. Returns the host time
  // just before the first send.
  Result<TimeNs> fire(const std::string& device_id);
  std::uint64_t acksMissing() const { return acks_missing_; }

 private:
  ActionTriggerParams params_;
  int fd_ = -1;
  std::uint16_t req_id_ = 0;
  std::uint64_t acks_missing_ = 0;
};

}  // namespace polarig::drivers::aravis
