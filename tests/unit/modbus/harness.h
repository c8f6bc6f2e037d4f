// Test harness for the Modbus back ends: a sim World on the real clock, our
// simulated controller, the back ends built through a registry as the daemon
// builds them, and helpers to run outside peers (socat, pymodbus, mbpoll) as
// child processes that are always killed with a deadline.
// Thread-safety: thread-bound (one test thread).
#pragma once

#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <spawn.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <memory>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <modbus/modbus.h>

#include "polarig/common/clock.h"
#include "polarig/drivers/light.h"
#include "polarig/drivers/modbus/backends.h"
#include "polarig/drivers/polarizer.h"
#include "polarig/drivers/registry.h"
#include "polarig/drivers/trigger.h"
#include "polarig/sim/modbus/server.h"
#include "polarig/sim/world.h"

extern char** environ;

namespace polarig::modbus_test {

inline std::vector<Vec3> fibonacciLeds(int n) {
  std::vector<Vec3> out;
  const double golden = M_PI * (3.0 - std::sqrt(5.0));
  for (int i = 0; i < n; ++i) {
    const double y = 1.0 - 2.0 * (i + 0.5) / n;
    const double r = std::sqrt(1.0 - y * y);
    out.push_back({r * std::cos(golden * i), y, r * std::sin(golden * i)});
  }
  return out;
}

inline TimeNs now() { return SteadyClock::instance().now(); }

// Polls `cond` until true or `timeout_ms` pass.
inline bool eventually(const std::function<bool()>& cond, int timeout_ms = 2000) {
  const TimeNs deadline = now() + timeout_ms * kMillisecond;
  while (now() < deadline) {
    if (cond()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  }
  return cond();
}

// The pattern a World shows at `t`, when it shows exactly one.
inline std::string shownAt(const sim::World& w, TimeNs t) {
  const sim::LightState s = w.lightAt(t);
  if (s.components.size() != 1) return "blend of " + std::to_string(s.components.size());
  return s.components[0].pattern.name();
}

inline drivers::DeviceConfig deviceConfig(drivers::DeviceKind kind, const std::string& id, nlohmann::json params,
                                          TimeNs latency = 1 * kMillisecond) {
  drivers::DeviceConfig c;
  c.id = id;
  c.kind = kind;
  c.backend = "modbus";
  c.params = std::move(params);
  c.timing.latency_ns = latency;
  c.where = "test: devices[" + id + "]";
  return c;
}

inline nlohmann::json tcpParams(int port, nlohmann::json extra = nlohmann::json::object()) {
  nlohmann::json p = {{"transport", "tcp"}, {"address", "127.0.0.1"}, {"port", port}, {"unit", 1},
                      {"response_timeout_ms", 200}, {"retries", 2}};
  for (auto& [k, v] : extra.items()) p[k] = v;
  return p;
}

inline nlohmann::json rtuParams(const std::string& tty, nlohmann::json extra = nlohmann::json::object()) {
  nlohmann::json p = {{"transport", "rtu"}, {"device", tty}, {"baud", 115200}, {"parity", "N"},
                      {"data_bits", 8},     {"stop_bits", 1}, {"unit", 1},     {"response_timeout_ms", 200},
                      {"retries", 2}};
  for (auto& [k, v] : extra.items()) p[k] = v;
  return p;
}

// The three Modbus devices, built through the registry like the daemon does.
struct ModbusRig {
  drivers::BackendRegistry registry;
  std::unique_ptr<drivers::Light> light;
  std::unique_ptr<drivers::Polarizer> polarizer;
  std::unique_ptr<drivers::TriggerOutput> trigger;

  ModbusRig(const nlohmann::json& params, const std::vector<Vec3>& leds,
            nlohmann::json light_extra = nlohmann::json::object(),
            nlohmann::json trigger_extra = nlohmann::json::object()) {
    drivers::registerModbusBackends(registry);
    nlohmann::json lp = params;
    for (auto& [k, v] : light_extra.items()) lp[k] = v;
    nlohmann::json tp = params;
    for (auto& [k, v] : trigger_extra.items()) tp[k] = v;
    auto l = registry.makeLight(deviceConfig(drivers::DeviceKind::Light, "light0", lp));
    auto p = registry.makePolarizer(deviceConfig(drivers::DeviceKind::Polarizer, "pol0", params));
    auto t = registry.makeTrigger(deviceConfig(drivers::DeviceKind::Trigger, "trig0", tp));
    if (!l || !p || !t) {
      ADD_FAILURE() << "back end construction failed: " << (!l ? l.error().message : !p ? p.error().message : t.error().message);
      return;
    }
    light = std::make_unique<drivers::Light>("light0", "modbus", drivers::DeviceTiming{}, std::move(l).value(), leds);
    polarizer = std::make_unique<drivers::Polarizer>("pol0", "modbus", drivers::DeviceTiming{}, std::move(p).value());
    trigger = std::make_unique<drivers::TriggerOutput>("trig0", "modbus", drivers::DeviceTiming{}, std::move(t).value());
  }
  Status openAll() {
    for (drivers::Device* d : std::initializer_list<drivers::Device*>{light.get(), polarizer.get(), trigger.get()}) {
      Status st = d->open();
      if (!st) return st;
    }
    return {};
  }
  ~ModbusRig() {
    if (light) light->close();
    if (polarizer) polarizer->close();
    if (trigger) trigger->close();
  }
};

// A child process killed (SIGTERM, then SIGKILL after 2 s) when this goes.
class Child {
 public:
  Child() = default;
  explicit Child(const std::vector<std::string>& argv, const std::string& log_path = "") {
    std::vector<char*> args;
    for (const auto& a : argv) args.push_back(const_cast<char*>(a.c_str()));
    args.push_back(nullptr);
    posix_spawn_file_actions_t fa;
    posix_spawn_file_actions_init(&fa);
    const std::string log = log_path.empty() ? "/dev/null" : log_path;
    posix_spawn_file_actions_addopen(&fa, 1, log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
    posix_spawn_file_actions_addopen(&fa, 2, log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
    if (posix_spawn(&pid_, args[0], &fa, nullptr, args.data(), environ) != 0) pid_ = -1;
    posix_spawn_file_actions_destroy(&fa);
  }
  Child(Child&& o) noexcept : pid_(o.pid_) { o.pid_ = -1; }
  Child& operator=(Child&& o) noexcept {
    kill();
    pid_ = o.pid_;
    o.pid_ = -1;
    return *this;
  }
  ~Child() { kill(); }
  bool started() const { return pid_ > 0; }
  bool running() const {
    if (pid_ <= 0) return false;
    int st = 0;
    return waitpid(pid_, &st, WNOHANG) == 0;
  }
  void kill() {
    if (pid_ <= 0) return;
    ::kill(pid_, SIGTERM);
    const TimeNs deadline = now() + 2 * kSecond;
    int st = 0;
    while (waitpid(pid_, &st, WNOHANG) == 0) {
      if (now() > deadline) {
        ::kill(pid_, SIGKILL);
        waitpid(pid_, &st, 0);
        break;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
    }
    pid_ = -1;
  }

 private:
  pid_t pid_ = -1;
};

// Runs a command to completion (deadline `timeout_ms`), returns exit code and output.
inline std::pair<int, std::string> runCommand(const std::vector<std::string>& argv, int timeout_ms = 5000) {
  char tmpl[] = "/tmp/polarig-modbus-out-XXXXXX";
  const int fd = mkstemp(tmpl);
  if (fd >= 0) ::close(fd);
  std::vector<char*> args;
  for (const auto& a : argv) args.push_back(const_cast<char*>(a.c_str()));
  args.push_back(nullptr);
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_addopen(&fa, 1, tmpl, O_WRONLY | O_TRUNC, 0644);
  posix_spawn_file_actions_adddup2(&fa, 1, 2);
  pid_t pid = -1;
  const int rc = posix_spawn(&pid, args[0], &fa, nullptr, args.data(), environ);
  posix_spawn_file_actions_destroy(&fa);
  if (rc != 0) return {-1, "spawn failed"};
  int st = 0;
  const TimeNs deadline = now() + timeout_ms * kMillisecond;
  int code = -2;
  while (true) {
    const pid_t r = waitpid(pid, &st, WNOHANG);
    if (r == pid) {
      code = WIFEXITED(st) ? WEXITSTATUS(st) : -3;
      break;
    }
    if (now() > deadline) {
      ::kill(pid, SIGKILL);
      waitpid(pid, &st, 0);
      break;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  std::ifstream in(tmpl);
  std::stringstream ss;
  ss << in.rdbuf();
  std::filesystem::remove(tmpl);
  return {code, ss.str()};
}

// A fresh temporary directory, removed with its contents.
class TempDir {
 public:
  TempDir() {
    char tmpl[] = "/tmp/polarig-modbus-XXXXXX";
    const char* d = mkdtemp(tmpl);
    path_ = d ? d : "/tmp";
  }
  ~TempDir() {
    std::error_code ec;
    if (path_ != "/tmp") std::filesystem::remove_all(path_, ec);
  }
  const std::string& path() const { return path_; }

 private:
  std::string path_;
};

// A pseudo-terminal pair from socat: what one end writes the other reads.
class PtyPair {
 public:
  explicit PtyPair(const std::string& dir) : a_(dir + "/A"), b_(dir + "/B") {
    if (access("/usr/bin/socat", X_OK) != 0) return;
    child_ = Child({"/usr/bin/socat", "-d", "-d", "pty,raw,echo=0,link=" + a_, "pty,raw,echo=0,link=" + b_},
                   dir + "/socat.log");
    ok_ = eventually([&] { return std::filesystem::exists(a_) && std::filesystem::exists(b_); }, 3000);
  }
  bool ok() const { return ok_; }
  // Kills socat: both ends hang up, as when a USB-serial adapter is pulled.
  void kill() {
    child_.kill();
    std::error_code ec;
    std::filesystem::remove(a_, ec);
    std::filesystem::remove(b_, ec);
  }
  const std::string& a() const { return a_; }
  const std::string& b() const { return b_; }

 private:
  std::string a_, b_;
  Child child_;
  bool ok_ = false;
};

// A TCP port free right now on 127.0.0.1 (for peers that need one up front).
inline int freePort() {
  const int s = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in sa{};
  sa.sin_family = AF_INET;
  sa.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  sa.sin_port = 0;
  bind(s, reinterpret_cast<sockaddr*>(&sa), sizeof sa);
  socklen_t len = sizeof sa;
  getsockname(s, reinterpret_cast<sockaddr*>(&sa), &len);
  ::close(s);
  return ntohs(sa.sin_port);
}

inline double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

}  // namespace polarig::modbus_test
