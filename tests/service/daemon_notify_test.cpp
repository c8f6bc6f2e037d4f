// The real polarigd on the embedded sim rig with a fake service manager's
// NOTIFY_SOCKET: READY=1 comes once, after the devices are open and the
// socket answers (measured: start -> READY=1), WATCHDOG=1 keeps coming while
// WATCHDOG_USEC is set, STOPPING=1 comes on SIGTERM before the exit. And
// --check-config: 0 for good configs (a hardware one included: no device is
// opened), 2 naming the problem for bad ones.
#include <gtest/gtest.h>
#include <stdlib.h>
#include <sys/wait.h>

#include <chrono>
#include <cstdio>
#include <fstream>

#include "../sim/daemon_fixture.h"
#include "notify_socket.h"

namespace polarig::servicetest {
namespace {

using namespace polarig::simtest;
using Clock = std::chrono::steady_clock;

struct Outcome {
  int status = -1;
  std::string output;
};

// Runs polarigd with `args`, stdout and stderr into one string.
Outcome runPolarigd(const std::vector<std::string>& args, const fs::path& dir) {
  std::vector<std::string> argv = {POLARIGD_BINARY};
  argv.insert(argv.end(), args.begin(), args.end());
  const fs::path out = dir / "out.txt";
  fs::remove(out);
  const pid_t pid = Daemon::spawn(argv, out);
  int status = 0;
  ::waitpid(pid, &status, 0);
  std::ifstream in(out);
  return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, std::string(std::istreambuf_iterator<char>(in), {})};
}

#ifndef POLARIG_NO_LIBSYSTEMD
TEST(ServiceNotify, ReadyOnlyWhenDevicesAreOpenAndTheSocketAnswers) {
  const fs::path dir = makeTempDir();
  NotifySocket notify(dir / "notify.sock");
  ::setenv("NOTIFY_SOCKET", notify.path().c_str(), 1);
  ::setenv("WATCHDOG_USEC", "1000000", 1);  // a ping every 500 ms
  Daemon d(dir);
  const auto started = Clock::now();
  const pid_t pid = Daemon::spawn({POLARIGD_BINARY, "--socket", d.socket().string(), "--storage",
                                   d.storage().string()},
                                  d.log());
  ::unsetenv("NOTIFY_SOCKET");
  ::unsetenv("WATCHDOG_USEC");

  // The first message must be READY=1 (nothing else is sent before it).
  auto first = notify.next(std::chrono::milliseconds(60000));
  const auto ready_at = Clock::now();
  ASSERT_TRUE(first) << "no READY=1 within 60 s; log:\n" << d.logText();
  ASSERT_TRUE(NotifySocket::hasLine(*first, "READY=1")) << *first;
  const double ms = std::chrono::duration<double, std::milli>(ready_at - started).count();
  std::printf("start -> READY=1: %.0f ms\n", ms);
  RecordProperty("start_to_ready_ms", static_cast<int>(ms));

  // At READY=1 the socket answers and every device is open.
  {
    Conn c(d.socket());
    const json devices = c.ok("devices.list").at("devices");
    ASSERT_FALSE(devices.empty());
    for (const auto& dev : devices) EXPECT_EQ(dev.value("state", ""), "ok") << dev.dump();
  }
  EXPECT_TRUE(notify.waitFor("WATCHDOG=1", std::chrono::milliseconds(10000))) << "no WATCHDOG=1";

  ::kill(pid, SIGTERM);
  auto stopping = notify.waitFor("STOPPING=1", std::chrono::milliseconds(20000));
  EXPECT_TRUE(stopping) << "no STOPPING=1 after SIGTERM";
  int status = 0;
  ::waitpid(pid, &status, 0);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << d.logText();
  fs::remove_all(dir);
}
#endif

TEST(ServiceNotify, NoReadyWhenTheRigCannotStart) {
  const fs::path dir = makeTempDir();
  NotifySocket notify(dir / "notify.sock");
  // A storage root that is a file: start-up fails before any device opens.
  std::ofstream(dir / "not-a-dir") << "x";
  ::setenv("NOTIFY_SOCKET", notify.path().c_str(), 1);
  Outcome r = runPolarigd({"--socket", (dir / "d.sock").string(), "--storage", (dir / "not-a-dir").string()}, dir);
  ::unsetenv("NOTIFY_SOCKET");
  EXPECT_NE(r.status, 0) << r.output;
  auto m = notify.next(std::chrono::milliseconds(200));
  EXPECT_FALSE(m && NotifySocket::hasLine(*m, "READY=1")) << "READY=1 from a daemon that did not start";
  fs::remove_all(dir);
}

TEST(CheckConfig, GoodConfigsPassWithoutOpeningDevices) {
  const fs::path dir = makeTempDir();
  Outcome sim = runPolarigd({"--check-config", POLARIG_SOURCE_DIR "/config/rig.sim.json"}, dir);
  EXPECT_EQ(sim.status, 0) << sim.output;
  EXPECT_NE(sim.output.find(": ok: rig \"embedded-sim-rig\""), std::string::npos) << sim.output;
  // GigE cameras at addresses nobody answers on, a Modbus controller that is
  // not there: a check that opened anything would fail or hang here.
  const auto t0 = Clock::now();
  Outcome stage = runPolarigd({"--check-config", POLARIG_SOURCE_DIR "/docs/examples/rig.stage.json"}, dir);
  EXPECT_EQ(stage.status, 0) << stage.output;
  EXPECT_NE(stage.output.find("ok: rig \"stage-a\""), std::string::npos) << stage.output;
  EXPECT_LT(std::chrono::duration<double>(Clock::now() - t0).count(), 30.0);
  EXPECT_FALSE(fs::exists(dir / "polarig-data"));
  fs::remove_all(dir);
}

TEST(CheckConfig, BadConfigsExit2NamingTheProblem) {
  const fs::path dir = makeTempDir();
  Outcome missing = runPolarigd({"--check-config", (dir / "nope.json").string()}, dir);
  EXPECT_EQ(missing.status, 2) << missing.output;
  EXPECT_NE(missing.output.find("nope.json"), std::string::npos) << missing.output;

  std::ofstream(dir / "broken.json") << "{\"format\": \"polarig.rig/1\", ";
  Outcome broken = runPolarigd({"--check-config", (dir / "broken.json").string()}, dir);
  EXPECT_EQ(broken.status, 2) << broken.output;
  EXPECT_NE(broken.output.find("broken.json"), std::string::npos) << broken.output;

  // Valid JSON, a device whose back end does not exist.
  json rig = readJson(POLARIG_SOURCE_DIR "/config/rig.sim.json");
  rig["devices"][0]["backend"] = "no-such-backend";
  std::ofstream(dir / "backend.json") << rig.dump(2);
  Outcome backend = runPolarigd({"--check-config", (dir / "backend.json").string()}, dir);
  EXPECT_EQ(backend.status, 2) << backend.output;
  EXPECT_NE(backend.output.find("no-such-backend"), std::string::npos) << backend.output;
  fs::remove_all(dir);
}

}  // namespace
}  // namespace polarig::servicetest
