#include "polarig/drivers/aravis/action.h"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace polarig::drivers::aravis {
namespace {

void put16(std::vector<std::uint8_t>& b, std::uint16_t v) {
  b.push_back(static_cast<std::uint8_t>(v >> 8));
  b.push_back(static_cast<std::uint8_t>(v));
}
void put32(std::vector<std::uint8_t>& b, std::uint32_t v) {
  put16(b, static_cast<std::uint16_t>(v >> 16));
  put16(b, static_cast<std::uint16_t>(v));
}

}  // namespace

std::vector<std::uint8_t> encodeActionCommand(const ActionKeys& keys, std::uint16_t req_id, bool ack_required,
                                              std::optional<std::uint64_t> action_time) {
  std::vector<std::uint8_t> b;
  b.push_back(0x42);  // GVCP key
  std::uint8_t flags = ack_required ? 0x01 : 0x00;
  if (action_time) flags |= 0x80;  // scheduled action: action_time follows
  b.push_back(flags);
  put16(b, kGvcpActionCmd);
  put16(b, action_time ? 20 : 12);
  put16(b, req_id);
  put32(b, keys.device_key);
  put32(b, keys.group_key);
  put32(b, keys.group_mask);
  if (action_time) {
    put32(b, static_cast<std::uint32_t>(*action_time >> 32));
    put32(b, static_cast<std::uint32_t>(*action_time));
  }
  return b;
}

ActionSender::ActionSender(ActionTriggerParams params) : params_(std::move(params)) {}
ActionSender::~ActionSender() { close(); }

Status ActionSender::open(const std::string& device_id) {
  if (fd_ >= 0) return {};
  for (const auto& d : params_.destinations) {
    in_addr a{};
    if (inet_pton(AF_INET, d.c_str(), &a) != 1)
      return paramError("params.destinations", "bad_value", device_id + ": \"" + d + "\" is not an IPv4 address");
  }
  fd_ = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (fd_ < 0) return deviceError(device_id, "socket_failed", device_id + ": socket: " + std::strerror(errno));
  const int yes = 1;
  ::setsockopt(fd_, SOL_SOCKET, SO_BROADCAST, &yes, sizeof yes);  // for 255.255.255.255 and subnet broadcasts
  return {};
}

void ActionSender::close() {
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

Result<TimeNs> ActionSender::fire(const std::string& device_id) {
  if (fd_ < 0) return deviceError(device_id, "not_open", device_id + ": action sender is not open");
  if (++req_id_ == 0) req_id_ = 1;  // GVCP request ids are non-zero
  const auto packet = encodeActionCommand(params_.keys, req_id_, params_.ack);
  const TimeNs t = SteadyClock::instance().now();
  for (const auto& d : params_.destinations) {
    sockaddr_in to{};
    to.sin_family = AF_INET;
    to.sin_port = htons(static_cast<std::uint16_t>(params_.port));
    inet_pton(AF_INET, d.c_str(), &to.sin_addr);
    if (::sendto(fd_, packet.data(), packet.size(), 0, reinterpret_cast<sockaddr*>(&to), sizeof to) < 0)
      return deviceError(device_id, "send_failed",
                         device_id + ": action command to " + d + ": " + std::strerror(errno));
  }
  if (!params_.ack) return t;
  std::size_t acks = 0;
  const TimeNs deadline = SteadyClock::instance().now() + msToNs(params_.ack_timeout_ms);
  while (acks < params_.destinations.size()) {
    const TimeNs left = deadline - SteadyClock::instance().now();
    if (left <= 0) break;
    pollfd p{fd_, POLLIN, 0};
    const int n = ::poll(&p, 1, static_cast<int>(std::max<TimeNs>(1, left / kMillisecond)));
    if (n <= 0) continue;
    std::uint8_t ack[64];
    const ssize_t got = ::recv(fd_, ack, sizeof ack, 0);
    if (got >= 8) {
      const std::uint16_t status = static_cast<std::uint16_t>(ack[0] << 8 | ack[1]);
      const std::uint16_t answer = static_cast<std::uint16_t>(ack[2] << 8 | ack[3]);
      const std::uint16_t ack_id = static_cast<std::uint16_t>(ack[6] << 8 | ack[7]);
      if (answer == kGvcpActionAck && ack_id == req_id_ && status == 0) ++acks;
    }
  }
  if (acks < params_.destinations.size()) {
    acks_missing_ += params_.destinations.size() - acks;
    return deviceError(device_id, "timeout",
                       device_id + ": " + std::to_string(params_.destinations.size() - acks) + " of " +
                           std::to_string(params_.destinations.size()) + " cameras did not acknowledge the action command within " +
                           std::to_string(params_.ack_timeout_ms) + " ms");
  }
  return t;
}

}  // namespace polarig::drivers::aravis
