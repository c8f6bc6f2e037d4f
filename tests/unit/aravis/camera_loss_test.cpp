// A camera that goes away, against cameras polarigd did not write: two
// arv-fake-gv-camera-0.8 processes (Aravis's standalone GigE Vision fake) as
// the stereo pair of a real polarigd, killed with SIGKILL (a camera losing
// power) mid-take and while idle, then started again. Checks what an operator
// sees: the take fails at once naming the camera (not the trigger), the camera
// is `disconnected` in devices.list, a start is refused naming it, and once the
// process is back polarigd reconnects by itself and the next take completes.
// Prints the stall on loss, the time to notice an idle loss and the time to
// recover. Its own main: exit 77 (CTest skip) without the tool or a private
// network namespace (the fakes need 127.0.0.2 and .3, which only a private
// loopback carries; polarigd, a child, inherits it).
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <thread>

#include "daemon_fixture.h"
#include "gvcp_probe.h"
#include "private_loopback.h"

extern char** environ;

namespace polarig::aravistest {
namespace {

using namespace std::chrono_literals;
using simtest::Conn;
using simtest::Daemon;
using simtest::json;
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

std::string g_tool;

std::string findTool() {
  for (const char* dir : {"/usr/bin", "/usr/local/bin", "/bin"}) {
    const std::string f = std::string(dir) + "/arv-fake-gv-camera-0.8";
    if (::access(f.c_str(), X_OK) == 0) return f;
  }
  return {};
}

long long msSince(Clock::time_point t0) {
  return std::chrono::duration_cast<std::chrono::milliseconds>(Clock::now() - t0).count();
}

// One standalone fake camera process: started, killed like a power loss,
// started again at the same address with the same serial.
class FakeCamera {
 public:
  FakeCamera(std::string address, std::string serial) : address_(std::move(address)), serial_(std::move(serial)) {}
  ~FakeCamera() { kill(SIGTERM); }

  // Starts the process and waits (bounded) until it answers GVCP.
  bool start() {
    std::vector<std::string> args = {g_tool, "-i", address_, "-s", serial_};
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    if (posix_spawn(&pid_, g_tool.c_str(), nullptr, nullptr, argv.data(), environ) != 0) {
      pid_ = -1;
      return false;
    }
    drivers::aravis::GvcpProbe probe;
    probe.setTarget(address_);
    for (int i = 0; i < 100; ++i) {  // 5 s at most
      if (probe.alive(50, 1)) return true;
      std::this_thread::sleep_for(50ms);
    }
    return false;
  }
  void kill(int sig = SIGKILL) {
    if (pid_ <= 0) return;
    ::kill(pid_, sig);
    for (int i = 0; i < 200 && sig != SIGKILL; ++i) {  // 2 s for TERM, then KILL
      if (::waitpid(pid_, nullptr, WNOHANG) == pid_) {
        pid_ = -1;
        return;
      }
      std::this_thread::sleep_for(10ms);
    }
    ::kill(pid_, SIGKILL);
    ::waitpid(pid_, nullptr, 0);
    pid_ = -1;
  }

 private:
  std::string address_, serial_;
  pid_t pid_ = -1;
};

json cameraDevice(const std::string& id, const std::string& address, const std::string& trigger = "software") {
  // The tool's default image (512 x 512 Mono8), software-triggered, with the
  // back end's default timing: the tool services a trigger only every 40 ms
  // and has no timestamp latch, which the trigger check at open measures
  // (docs/backends/aravis.md "Trigger check"); nothing here is tuned to it.
  return {{"id", id},
          {"kind", "camera"},
          {"backend", "aravis"},
          {"timeout_ms", 500},
          {"buffer_pool_frames", 8},
          {"calibration",
           {{"width", 512}, {"height", 512}, {"fx", 1400.0}, {"fy", 1400.0}, {"cx", 255.5}, {"cy", 255.5},
            {"rotation", {1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0}},
            {"translation", {0.0, 0.0, 1.0}}}},
          {"params", {{"device", address}, {"trigger", trigger}, {"pixel_format", "Mono8"}}}};
}

fs::path writeConfig(const fs::path& dir) {
  json cfg = {{"format", "polarig.rig/1"},
              {"name", "two-outside-gige-cameras"},
              {"leds", {{"layout", "fibonacci"}, {"count", 156}}},
              {"reconstruction", {{"after_take", false}}},
              {"devices",
               {cameraDevice("cam0", "127.0.0.2"),
                cameraDevice("cam1", "127.0.0.3"),
                {{"id", "leds"}, {"kind", "light"}, {"backend", "sim"}, {"latency_ms", 1}},
                {{"id", "polarizer"}, {"kind", "polarizer"}, {"backend", "sim"}, {"latency_ms", 20}},
                {{"id", "trigger"},
                 {"kind", "trigger"},
                 {"backend", "aravis-software"},
                 {"params", {{"cameras", {"cam0", "cam1"}}}}}}}};
  const fs::path p = dir / "rig.json";
  std::ofstream(p) << cfg.dump(2);
  return p;
}

std::string stateOf(Conn& c, const std::string& id) {
  const json list = c.ok("devices.list");
  for (const json& d : list.at("devices"))
    if (d.at("id") == id) return d.at("state");
  return "(none)";
}

json takeAndWait(Conn& c, const std::string& expression) {
  const json started = c.ok("capture.start", {{"expression", expression}});
  if (!started.contains("take_id")) return started;
  return c.ok("capture.wait", {{"take_id", started.at("take_id")}, {"timeout_s", 60}}, 70000);
}

TEST(AravisCameraLoss, LostMidTakeAndIdleIsNamedAndRecoveredByItself) {
  FakeCamera fake0("127.0.0.2", "LOSS0"), fake1("127.0.0.3", "LOSS1");
  ASSERT_TRUE(fake0.start()) << "arv-fake-gv-camera-0.8 did not answer at 127.0.0.2";
  ASSERT_TRUE(fake1.start()) << "arv-fake-gv-camera-0.8 did not answer at 127.0.0.3";
  const fs::path dir = simtest::makeTempDir();
  Daemon daemon(dir);
  daemon.start({"--config", writeConfig(dir).string()});
  Conn c(daemon.socket());
  c.ok("session.open", {{"subject", "cameraloss"}});
  Conn events(daemon.socket());
  events.ok("events.subscribe", {{"topics", {"device.", "shot.", "take."}}});

  const json devices = c.ok("devices.list");
  for (const json& d : devices.at("devices"))
    if (d.at("kind") == "camera")
      std::printf("%s: timestamp %s, trigger check %s\n", d.at("id").get<std::string>().c_str(),
                  d.at("info").at("timestamp").dump().c_str(), d.at("info").at("trigger").value("check", json()).dump().c_str());
  const json first = takeAndWait(c, "baseline");
  ASSERT_EQ(first.value("status", ""), "complete") << first.dump() << "\n" << daemon.logText();
  const json counters = c.ok("rig.status").at("counters");
  EXPECT_EQ(counters.at("frames_unexpected"), 0) << "default timing against the tool: " << counters.dump();

  // --- mid-take: cam1 loses power after the first shot ----------------------
  const std::string id = c.ok("capture.start", {{"expression", "midtake"}}).at("take_id");
  const auto ofThisTake = [&](const json& e) { return e.value("take_id", "") == id; };
  events.waitEvent("shot.completed", 20000, ofThisTake);
  const auto killed = Clock::now();
  fake1.kill();
  events.waitEvent("take.failed", 20000, ofThisTake);
  const long long stall_ms = msSince(killed);
  const json r = c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 30}}, 40000);
  std::printf("camera killed mid-take: take ended %lld ms later: %s\n", stall_ms, r.dump().c_str());
  EXPECT_EQ(r.value("status", ""), "failed") << r.dump();
  ASSERT_TRUE(r.contains("error")) << r.dump();
  EXPECT_EQ(r.at("error").value("device", ""), "cam1") << "the camera is named, not the trigger: " << r.dump();
  EXPECT_EQ(r.at("error").value("reason", ""), "disconnected") << r.dump();
  EXPECT_LT(stall_ms, 2000) << "Aravis's own GVCP retries (2.5 s) were waited for";
  EXPECT_EQ(stateOf(c, "cam1"), "disconnected");
  EXPECT_EQ(stateOf(c, "trigger"), "ok");
  EXPECT_EQ(c.ok("rig.status").at("state"), "fault");
  const json refused = c.err("capture.start", {{"expression", "while-gone"}});
  EXPECT_EQ(refused.at("code"), -32002) << refused.dump();
  EXPECT_EQ(refused.at("data").value("device", ""), "cam1") << refused.dump();

  const auto restarted1 = Clock::now();
  ASSERT_TRUE(fake1.start());
  events.waitEvent("device.recovered", 20000, [](const json& e) { return e.value("device", "") == "cam1"; });
  const long long recover1_ms = msSince(restarted1);
  std::printf("cam1 back: reconnected by polarigd %lld ms after the process answered\n", recover1_ms);
  EXPECT_EQ(stateOf(c, "cam1"), "ok");
  const json after1 = takeAndWait(c, "after-midtake-loss");
  EXPECT_EQ(after1.value("status", ""), "complete") << after1.dump() << "\n" << daemon.logText();

  // --- idle: cam0 loses power between takes ---------------------------------
  const auto killed0 = Clock::now();
  fake0.kill();
  events.waitEvent("device.fault", 10000, [](const json& e) { return e.value("device", "") == "cam0"; });
  const long long notice_ms = msSince(killed0);
  std::printf("camera killed while idle: device.fault after %lld ms\n", notice_ms);
  EXPECT_LT(notice_ms, 3000);
  EXPECT_EQ(stateOf(c, "cam0"), "disconnected");
  const json refused0 = c.err("capture.start", {{"expression", "while-gone"}});
  EXPECT_EQ(refused0.at("code"), -32002) << refused0.dump();
  EXPECT_EQ(refused0.at("data").value("device", ""), "cam0") << refused0.dump();

  const auto restarted0 = Clock::now();
  ASSERT_TRUE(fake0.start());
  events.waitEvent("device.recovered", 20000, [](const json& e) { return e.value("device", "") == "cam0"; });
  std::printf("cam0 back: reconnected by polarigd %lld ms after the process answered\n", msSince(restarted0));
  const json after0 = takeAndWait(c, "after-idle-loss");
  EXPECT_EQ(after0.value("status", ""), "complete") << after0.dump() << "\n" << daemon.logText();

  EXPECT_EQ(daemon.stop(), 0);
  fs::remove_all(dir);
}

// A camera set to trigger on Line0 whose line is not wired (the tool has no
// lines at all) exposes never: devices.probe's trigger check names it.
TEST(AravisCameraLoss, UnwiredLineTriggerIsReportedByTheProbe) {
  FakeCamera fake("127.0.0.4", "LINE0");
  ASSERT_TRUE(fake.start()) << "arv-fake-gv-camera-0.8 did not answer at 127.0.0.4";
  const fs::path dir = simtest::makeTempDir();
  json cfg = {{"format", "polarig.rig/1"},
              {"name", "unwired-line"},
              {"leds", {{"layout", "fibonacci"}, {"count", 156}}},
              {"reconstruction", {{"after_take", false}}},
              {"devices",
               {cameraDevice("cam0", "127.0.0.4", "line"),
                {{"id", "leds"}, {"kind", "light"}, {"backend", "sim"}, {"latency_ms", 1}},
                {{"id", "polarizer"}, {"kind", "polarizer"}, {"backend", "sim"}, {"latency_ms", 20}},
                {{"id", "trigger"}, {"kind", "trigger"}, {"backend", "sim"}}}}};
  std::ofstream(dir / "rig.json") << cfg.dump(2);
  Daemon daemon(dir);
  daemon.start({"--config", (dir / "rig.json").string()});
  Conn c(daemon.socket());
  const json probe = c.ok("devices.probe", json::object(), 30000);
  const json check = probe.at("trigger_check");
  std::printf("trigger check: %s\n", check.dump().c_str());
  EXPECT_FALSE(check.at("ok").get<bool>()) << check.dump();
  ASSERT_EQ(check.at("cameras").size(), 1u);
  EXPECT_EQ(check.at("cameras")[0].at("id"), "cam0");
  EXPECT_FALSE(check.at("cameras")[0].at("exposed").get<bool>()) << check.dump();
  EXPECT_EQ(daemon.stop(), 0);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace polarig::aravistest

int main(int argc, char** argv) {
  polarig::aravistest::g_tool = polarig::aravistest::findTool();
  if (polarig::aravistest::g_tool.empty()) {
    std::printf("SKIP: arv-fake-gv-camera-0.8 not found (Debian package aravis-tools)\n");
    return 77;
  }
  const std::string why = polarig::aravistest::enterPrivateLoopback();
  if (!why.empty()) {
    std::printf("SKIP: no private network namespace for the cameras' addresses: %s\n", why.c_str());
    return 77;
  }
  ::testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
