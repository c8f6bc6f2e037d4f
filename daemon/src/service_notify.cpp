#include "service_notify.h"

#include <poll.h>
#include <sys/stat.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <cstring>

#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>

#ifdef POLARIG_HAVE_LIBSYSTEMD
#include <spdlog/sinks/systemd_sink.h>
#include <systemd/sd-daemon.h>
#endif

namespace polarig::daemon {

ServiceNotifier::~ServiceNotifier() { stopWatchdog(); }

void ServiceNotifier::notify(const std::string& message) {
#ifdef POLARIG_HAVE_LIBSYSTEMD
  // 0: nothing to send to (not under systemd); < 0: the manager's socket
  // refused it, which must not stop the daemon.
  if (const int rc = sd_notify(0, message.c_str()); rc < 0)
    spdlog::warn("service: sd_notify(\"{}\") failed: {}", message.substr(0, message.find('\n')), std::strerror(-rc));
#else
  static std::once_flag said;
  if (const char* s = std::getenv("NOTIFY_SOCKET"); s && *s)
    std::call_once(said, [] {
      spdlog::warn("service: NOTIFY_SOCKET is set but this polarigd was built without libsystemd; "
                   "READY=1 is never sent (use Type=simple, or build with libsystemd-dev)");
    });
  (void)message;
#endif
}

void ServiceNotifier::ready(const std::string& status) { notify("READY=1\nSTATUS=" + status); }

void ServiceNotifier::stopping(const std::string& status) { notify("STOPPING=1\nSTATUS=" + status); }

void ServiceNotifier::status(const std::string& status) { notify("STATUS=" + status); }

std::chrono::microseconds ServiceNotifier::watchdogTimeout() const {
#ifdef POLARIG_HAVE_LIBSYSTEMD
  std::uint64_t usec = 0;
  if (sd_watchdog_enabled(0, &usec) > 0) return std::chrono::microseconds(usec);
#endif
  return std::chrono::microseconds(0);
}

void ServiceNotifier::startWatchdog(Probe probe) {
  const auto timeout = watchdogTimeout();
  if (timeout.count() <= 0) return;
  std::lock_guard<std::mutex> g(mutex_);
  if (watchdog_.joinable()) return;
  stop_watchdog_ = false;
  spdlog::info("service: watchdog every {} ms (WatchdogSec {} s)", timeout.count() / 2000,
               static_cast<double>(timeout.count()) / 1e6);
  watchdog_ = std::thread([this, probe = std::move(probe), timeout] { watchdogLoop(probe, timeout); });
}

void ServiceNotifier::stopWatchdog() {
  std::thread t;
  {
    std::lock_guard<std::mutex> g(mutex_);
    stop_watchdog_ = true;
    cv_.notify_all();
    t = std::move(watchdog_);
  }
  if (t.joinable()) t.join();
}

void ServiceNotifier::watchdogLoop(Probe probe, std::chrono::microseconds timeout) {
  // Ping at half the timeout (sd_watchdog_enabled(3)); the probe gets a
  // quarter, so a slow answer still leaves a ping in time.
  const auto period = std::chrono::duration_cast<std::chrono::milliseconds>(timeout / 2);
  const auto probe_deadline = std::max(std::chrono::milliseconds(1), period / 2);
  std::uint64_t missed = 0;
  std::unique_lock<std::mutex> lock(mutex_);
  while (!stop_watchdog_) {
    lock.unlock();
    const bool alive = probe(probe_deadline);
    lock.lock();
    if (stop_watchdog_) break;
    if (alive) {
      notify("WATCHDOG=1");
      missed = 0;
    } else if (++missed == 1 || missed % 10 == 0) {
      spdlog::warn("service: the daemon did not answer its own socket within {} ms ({} in a row); "
                   "no watchdog ping", probe_deadline.count(), missed);
    }
    cv_.wait_for(lock, period, [this] { return stop_watchdog_; });
  }
}

namespace {

#ifdef POLARIG_HAVE_LIBSYSTEMD
bool stderrIsJournal() {
  const char* stream = std::getenv("JOURNAL_STREAM");
  if (!stream || !*stream) return false;
  struct stat st {};
  if (::fstat(STDERR_FILENO, &st) != 0) return false;
  unsigned long long dev = 0, ino = 0;
  if (std::sscanf(stream, "%llu:%llu", &dev, &ino) != 2) return false;
  return dev == static_cast<unsigned long long>(st.st_dev) && ino == static_cast<unsigned long long>(st.st_ino);
}
#endif

}  // namespace

std::shared_ptr<spdlog::logger> makeDaemonLogger(const std::string& name) {
#ifdef POLARIG_HAVE_LIBSYSTEMD
  if (stderrIsJournal()) return std::make_shared<spdlog::logger>(name, std::make_shared<spdlog::sinks::systemd_sink_mt>(name));
#endif
  auto logger = spdlog::stderr_color_mt(name);
  return logger;
}

bool socketAnswersStatus(const std::string& path, std::chrono::milliseconds deadline) {
  using Clock = std::chrono::steady_clock;
  const auto until = Clock::now() + deadline;
  if (path.size() >= sizeof(sockaddr_un::sun_path)) return false;
  const int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
  if (fd < 0) return false;
  struct Closer {
    int held;
    ~Closer() { ::close(held); }
  } closer{fd};
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  std::snprintf(addr.sun_path, sizeof addr.sun_path, "%s", path.c_str());
  // A Unix socket connects at once or fails (EAGAIN: backlog full).
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) != 0) return false;
  const std::string request = R"({"jsonrpc":"2.0","id":"watchdog","method":"rig.status"})" "\n";
  if (::send(fd, request.data(), request.size(), MSG_NOSIGNAL) != static_cast<ssize_t>(request.size()))
    return false;
  std::string answer;
  char buf[4096];
  while (answer.find('\n') == std::string::npos) {
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(until - Clock::now());
    if (left.count() <= 0) return false;
    pollfd p{fd, POLLIN, 0};
    if (::poll(&p, 1, static_cast<int>(left.count())) <= 0) continue;
    const ssize_t n = ::recv(fd, buf, sizeof buf, 0);
    if (n <= 0) return false;
    answer.append(buf, static_cast<std::size_t>(n));
  }
  // Any answer to the call, result or error, shows the I/O thread and the
  // service answer; only silence is a failure.
  return answer.find("\"watchdog\"") != std::string::npos;
}

}  // namespace polarig::daemon
