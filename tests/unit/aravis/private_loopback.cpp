// The private loopback of private_loopback.h.
#include <arpa/inet.h>
#include <net/if.h>
#include <netinet/in.h>
#include <sched.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstring>

#include "private_loopback.h"

namespace polarig::aravistest {
namespace {
bool g_ok = false;
std::string g_problem = "not tried";

std::string sysError(const char* what) { return std::string(what) + ": " + std::strerror(errno); }
}  // namespace

std::string enterPrivateLoopback() {
  if (::unshare(CLONE_NEWNET) != 0) return g_problem = sysError("unshare(CLONE_NEWNET)");
  const int s = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (s < 0) return g_problem = sysError("socket");
  ifreq ifr{};
  std::snprintf(ifr.ifr_name, IFNAMSIZ, "lo");
  if (::ioctl(s, SIOCGIFFLAGS, &ifr) != 0) return g_problem = sysError("SIOCGIFFLAGS lo");
  ifr.ifr_flags = static_cast<short>(ifr.ifr_flags | IFF_UP | IFF_RUNNING);
  if (::ioctl(s, SIOCSIFFLAGS, &ifr) != 0) return g_problem = sysError("SIOCSIFFLAGS lo up");
  for (int i = 2; i <= 60; ++i) {
    ifreq a{};
    std::snprintf(a.ifr_name, IFNAMSIZ, "lo:%d", i);
    sockaddr_in sin{};
    sin.sin_family = AF_INET;
    inet_pton(AF_INET, ("127.0.0." + std::to_string(i)).c_str(), &sin.sin_addr);
    std::memcpy(&a.ifr_addr, &sin, sizeof sin);
    if (::ioctl(s, SIOCSIFADDR, &a) != 0) {
      ::close(s);
      return g_problem = sysError("SIOCSIFADDR 127.0.0.x");
    }
  }
  ::close(s);
  g_ok = true;
  g_problem.clear();
  return {};
}

bool privateLoopback() { return g_ok; }
const std::string& privateLoopbackProblem() { return g_problem; }

}  // namespace polarig::aravistest

