// A fake service manager's end of sd_notify: a Unix datagram socket bound in
// a temporary directory, whose path goes into NOTIFY_SOCKET.
#pragma once

#include <poll.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <optional>
#include <stdexcept>
#include <string>

namespace polarig::servicetest {

class NotifySocket {
 public:
  explicit NotifySocket(const std::filesystem::path& path) : path_(path) {
    fd_ = ::socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    if (fd_ < 0) throw std::runtime_error("socket(AF_UNIX, SOCK_DGRAM) failed");
    sockaddr_un addr{};
    addr.sun_family = AF_UNIX;
    std::snprintf(addr.sun_path, sizeof addr.sun_path, "%s", path.c_str());
    if (::bind(fd_, reinterpret_cast<sockaddr*>(&addr), sizeof addr) != 0)
      throw std::runtime_error("bind " + path.string() + " failed");
  }
  ~NotifySocket() {
    ::close(fd_);
    std::error_code ec;
    std::filesystem::remove(path_, ec);
  }
  const std::filesystem::path& path() const { return path_; }

  // The next datagram, or nothing within `timeout`.
  std::optional<std::string> next(std::chrono::milliseconds timeout) {
    pollfd p{fd_, POLLIN, 0};
    if (::poll(&p, 1, static_cast<int>(timeout.count())) <= 0) return std::nullopt;
    char buf[4096];
    const ssize_t n = ::recv(fd_, buf, sizeof buf, 0);
    if (n < 0) return std::nullopt;
    return std::string(buf, static_cast<std::size_t>(n));
  }

  // Waits for a datagram holding `line` (e.g. "READY=1") as one of its lines.
  std::optional<std::string> waitFor(const std::string& line, std::chrono::milliseconds timeout) {
    const auto until = std::chrono::steady_clock::now() + timeout;
    while (std::chrono::steady_clock::now() < until) {
      auto left = std::chrono::duration_cast<std::chrono::milliseconds>(until - std::chrono::steady_clock::now());
      auto m = next(left);
      if (!m) break;
      if (hasLine(*m, line)) return m;
    }
    return std::nullopt;
  }

  static bool hasLine(const std::string& message, const std::string& line) {
    std::size_t pos = 0;
    while (pos <= message.size()) {
      const std::size_t end = message.find('\n', pos);
      if (message.compare(pos, (end == std::string::npos ? message.size() : end) - pos, line) == 0) return true;
      if (end == std::string::npos) break;
      pos = end + 1;
    }
    return false;
  }

 private:
  std::filesystem::path path_;
  int fd_ = -1;
};

}  // namespace polarig::servicetest
