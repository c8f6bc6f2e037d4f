#include "gvcp_probe.h"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include "polarig/common/clock.h"

namespace polarig::drivers::aravis {

GvcpProbe::~GvcpProbe() {
  if (fd_ >= 0) ::close(fd_);
}

bool GvcpProbe::setTarget(const std::string& ipv4) {
  in_addr a{};
  has_target_ = inet_pton(AF_INET, ipv4.c_str(), &a) == 1;
  if (has_target_) {
    addr_ = a.s_addr;
    target_ = ipv4;
  }
  return has_target_;
}

bool GvcpProbe::alive(int timeout_ms, int tries) {
  if (!has_target_) return true;  // nothing to say: other checks decide
  if (fd_ < 0) fd_ = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (fd_ < 0) return true;
  sockaddr_in to{};
  to.sin_family = AF_INET;
  to.sin_port = htons(3956);
  to.sin_addr.s_addr = addr_;
  for (int t = 0; t < tries; ++t) {
    if (++req_id_ == 0) req_id_ = 0x8000;
    // READREG_CMD (0x0080), ack required, one address: 0x0938 (heartbeat timeout).
    const std::uint8_t cmd[12] = {0x42, 0x01, 0x00, 0x80, 0x00, 0x04,
                                  static_cast<std::uint8_t>(req_id_ >> 8), static_cast<std::uint8_t>(req_id_),
                                  0x00, 0x00, 0x09, 0x38};
    if (::sendto(fd_, cmd, sizeof cmd, 0, reinterpret_cast<sockaddr*>(&to), sizeof to) < 0) continue;
    const TimeNs deadline = SteadyClock::instance().now() + msToNs(timeout_ms);
    while (true) {
      const TimeNs left = deadline - SteadyClock::instance().now();
      if (left <= 0) break;
      pollfd p{fd_, POLLIN, 0};
      if (::poll(&p, 1, static_cast<int>((left + kMillisecond - 1) / kMillisecond)) <= 0) continue;
      std::uint8_t ack[64];
      sockaddr_in from{};
      socklen_t fl = sizeof from;
      const ssize_t n = ::recvfrom(fd_, ack, sizeof ack, 0, reinterpret_cast<sockaddr*>(&from), &fl);
      if (n < 8 || from.sin_addr.s_addr != addr_) continue;
      const std::uint16_t ack_id = static_cast<std::uint16_t>(ack[6] << 8 | ack[7]);
      if (ack_id == req_id_) return true;  // any status: the device answered
    }
  }
  return false;
}

}  // namespace polarig::drivers::aravis
