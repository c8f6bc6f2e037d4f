// polarigd's side of systemd's service protocol (sd_notify(3), Type=notify):
// READY=1 once the devices are open and the socket listens, STOPPING=1 when
// it begins to stop, STATUS= lines for `systemctl status`, and WATCHDOG=1 from
// a thread of its own while the daemon answers a call on its own socket (so a
// wedged I/O thread or service lock stops the pings and systemd restarts it).
// Not under systemd (no NOTIFY_SOCKET), every call does nothing; a build
// without libsystemd says so once if NOTIFY_SOCKET is set.
// Thread-safety: thread-safe.
#pragma once

#include <chrono>
#include <memory>
#include <condition_variable>
#include <functional>
#include <mutex>
#include <string>
#include <thread>

#include <spdlog/logger.h>

namespace polarig::daemon {

class ServiceNotifier {
 public:
  // Whether the daemon is alive, answered within `deadline`; called from the
  // watchdog thread every half WatchdogSec.
  using Probe = std::function<bool(std::chrono::milliseconds deadline)>;

  ServiceNotifier() = default;
  ~ServiceNotifier();  // stops the watchdog
  ServiceNotifier(const ServiceNotifier&) = delete;
  ServiceNotifier& operator=(const ServiceNotifier&) = delete;

  void ready(const std::string& status);
  void stopping(const std::string& status);
  void status(const std::string& status);
  // Starts the watchdog loop when the service manager asked for one
  // (WatchdogSec= sets WATCHDOG_USEC for this process); else does nothing.
  void startWatchdog(Probe probe);
  void stopWatchdog();
  // The interval systemd expects pings within (0: no watchdog).
  std::chrono::microseconds watchdogTimeout() const;

 private:
  void notify(const std::string& message);
  void watchdogLoop(Probe probe, std::chrono::microseconds timeout);

  std::mutex mutex_;
  std::condition_variable cv_;
  bool stop_watchdog_ = false;
  std::thread watchdog_;
};

// The daemon's logger: to the journal with each line's priority when stderr
// is the journal (systemd sets JOURNAL_STREAM to its device and inode), else
// to stderr with times and levels as before.
std::shared_ptr<spdlog::logger> makeDaemonLogger(const std::string& name);

// A Probe for polarigd: one `rig.status` call over the Unix socket at `path`,
// true when its answer arrives within the deadline. Reentrant.
bool socketAnswersStatus(const std::string& path, std::chrono::milliseconds deadline);

}  // namespace polarig::daemon
