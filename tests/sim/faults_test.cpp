// Every simulated fault through sim.fault, with its documented outcome
// (docs/faults.md): transient faults re-shoot the shot and the take completes;
// a fault that outlasts the retry limit, or a lost device, fails the take with
// a reason that names the device; the daemon lives on.
#include <cstdio>

#include "daemon_fixture.h"

namespace polarig::simtest {
namespace {

class FaultTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new fs::path(makeTempDir());
    daemon_ = new Daemon(*dir_);
    daemon_->start();
    Conn c(daemon_->socket());
    c.ok("session.open", {{"subject", "faults"}});
  }
  static void TearDownTestSuite() {
    EXPECT_EQ(daemon_->stop(), 0);
    delete daemon_;
    fs::remove_all(*dir_);
    delete dir_;
  }
  void SetUp() override {
    // Every device healthy before each case.
    Conn c(daemon_->socket());
    for (const char* d : {"cam0", "cam1", "leds", "polarizer", "trigger"})
      c.ok("sim.fault", {{"device", d}, {"fault", "clear"}});
  }

  // Injects a fault, runs one take, returns {result, manifest}.
  std::pair<json, json> takeWith(const std::string& device, const std::string& fault, int count) {
    Conn c(daemon_->socket());
    c.ok("sim.fault", {{"device", device}, {"fault", fault}, {"count", count}});
    const std::string id = c.ok("capture.start", {{"expression", fault}}).at("take_id");
    const json r = c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 60}}, 70000);
    const json m = readJson(fs::path(r.at("path").get<std::string>()) / "take.json");
    return {r, m};
  }
  void expectCompleteWithRetake(const std::string& device, const std::string& fault) {
    auto [r, m] = takeWith(device, fault, 1);
    EXPECT_EQ(r.at("status"), "complete") << device << " " << fault << ": " << r.dump();
    EXPECT_EQ(m.at("shots").size(), 15u);
    EXPECT_GE(m.at("timing").at("shots_retaken").get<int>(), 1) << device << " " << fault;
  }
  void expectFailedNaming(const std::string& device, const std::string& fault, int count) {
    auto [r, m] = takeWith(device, fault, count);
    EXPECT_EQ(r.at("status"), "failed") << device << " " << fault;
    EXPECT_EQ(m.at("status"), "failed");
    EXPECT_EQ(m.at("error").at("device"), device) << m.at("error").dump();
    EXPECT_FALSE(m.at("error").at("message").get<std::string>().empty());
    Conn c(daemon_->socket());
    c.ok("rig.status");  // alive
  }

  static std::string stateOf(Conn& c, const std::string& device) {
    const json list = c.ok("devices.list");
    for (const auto& d : list.at("devices"))
      if (d.at("id") == device) return d.at("state");
    return "(no such device)";
  }
  // The rig state follows device events through the service's worker: poll.
  static std::string rigStateSoon(Conn& c, const std::string& want) {
    std::string s;
    for (int i = 0; i < 100; ++i) {
      s = c.ok("rig.status").at("state");
      if (s == want) break;
      std::this_thread::sleep_for(milliseconds(20));
    }
    return s;
  }

  static fs::path* dir_;
  static Daemon* daemon_;
};
fs::path* FaultTest::dir_ = nullptr;
Daemon* FaultTest::daemon_ = nullptr;

TEST_F(FaultTest, DroppedFrameIsReshot) { expectCompleteWithRetake("cam0", "drop_frame"); }
TEST_F(FaultTest, CorruptFrameIsReshot) { expectCompleteWithRetake("cam1", "corrupt_frame"); }
TEST_F(FaultTest, LateFrameIsReshot) { expectCompleteWithRetake("cam0", "timeout"); }
TEST_F(FaultTest, StuckPolarizerIsReshot) { expectCompleteWithRetake("polarizer", "stuck"); }
TEST_F(FaultTest, SlowPolarizerIsReshot) { expectCompleteWithRetake("polarizer", "slow"); }
TEST_F(FaultTest, LightTimeoutIsReshot) { expectCompleteWithRetake("leds", "timeout"); }
TEST_F(FaultTest, TriggerTimeoutIsReshot) { expectCompleteWithRetake("trigger", "timeout"); }

TEST_F(FaultTest, SlowLightCompletesButTheSequencerCannotSeeIt) {
  // Without a read-back the sequencer trusts the configured settle time; the
  // unsettled light shows only in the pixels (covered by the sim unit tests).
  auto [r, m] = takeWith("leds", "slow", 1);
  EXPECT_EQ(r.at("status"), "complete");
}

TEST_F(FaultTest, SlowCameraCompletes) {
  auto [r, m] = takeWith("cam0", "slow", 1);
  EXPECT_TRUE(r.at("status") == "complete") << r.dump();
}

TEST_F(FaultTest, DropsBeyondTheRetryLimitFailTheTakeNamingTheCamera) {
  expectFailedNaming("cam0", "drop_frame", 50);
}

TEST_F(FaultTest, StuckBeyondTheRetryLimitFailsNamingThePolarizer) {
  expectFailedNaming("polarizer", "stuck", 50);
}

TEST_F(FaultTest, PolarizerTimeoutBeforeTheFirstShotCompletes) {
  // The read-back before the first shot times out: the position is unknown,
  // so the first shot moves the polarizer and checks it; nothing is lost.
  auto [r, m] = takeWith("polarizer", "timeout", 1);
  EXPECT_EQ(r.at("status"), "complete") << r.dump();
  EXPECT_EQ(m.at("shots").size(), 15u);
  Conn c(daemon_->socket());
  EXPECT_EQ(stateOf(c, "polarizer"), "ok");
}

TEST_F(FaultTest, DroppedPulseIsReshot) { expectCompleteWithRetake("trigger", "drop_pulse"); }

// A device lost while idle is noticed without a take (the link supervisor
// polls every back end's link), and a start is then refused naming it.
TEST_F(FaultTest, DeviceLostWhileIdleIsNoticedAndRefusesTheStart) {
  for (const char* device : {"cam1", "leds", "polarizer", "trigger"}) {
    Conn c(daemon_->socket());
    c.ok("events.subscribe", {{"topics", {"device."}}});
    c.ok("sim.fault", {{"device", device}, {"fault", "disconnect"}});
    const json fault = c.waitEvent("device.fault", 5000, [&](const json& e) { return e.value("device", "") == device; });
    EXPECT_EQ(fault.value("state", ""), "disconnected") << fault.dump();
    EXPECT_EQ(stateOf(c, device), "disconnected") << device;
    EXPECT_EQ(rigStateSoon(c, "fault"), "fault") << device;
    const json e = c.err("capture.start", {{"expression", "refused"}});
    EXPECT_EQ(e.at("code"), -32002) << device << " " << e.dump();
    EXPECT_EQ(e.at("data").value("device", ""), device) << e.dump();
    c.ok("sim.fault", {{"device", device}, {"fault", "reconnect"}});
    EXPECT_EQ(stateOf(c, device), "ok");
  }
  Conn c(daemon_->socket());
  const std::string id = c.ok("capture.start", {{"expression", "after"}}).at("take_id");
  EXPECT_EQ(c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 60}}, 70000).at("status"), "complete");
}

// A camera that goes away and comes back by itself (power-cycled: nothing
// calls reconnect) is reconnected without a restart, and the next take completes.
TEST_F(FaultTest, CameraOutageIsRecoveredByItself) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"device."}}});
  const auto t0 = std::chrono::steady_clock::now();
  c.ok("sim.fault", {{"device", "cam0"}, {"fault", "outage"}, {"count", 1000}});
  c.waitEvent("device.fault", 5000, [](const json& e) { return e.value("device", "") == "cam0"; });
  const auto noticed = std::chrono::steady_clock::now();
  c.waitEvent("device.recovered", 15000, [](const json& e) { return e.value("device", "") == "cam0"; });
  const auto back = std::chrono::steady_clock::now();
  const auto ms = [](auto d) { return std::chrono::duration_cast<milliseconds>(d).count(); };
  std::printf("cam0 outage of 1000 ms: noticed after %lld ms, reconnected %lld ms after it ended\n",
              static_cast<long long>(ms(noticed - t0)), static_cast<long long>(ms(back - t0) - 1000));
  EXPECT_EQ(stateOf(c, "cam0"), "ok");
  const std::string id = c.ok("capture.start", {{"expression", "after-outage"}}).at("take_id");
  EXPECT_EQ(c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 60}}, 70000).at("status"), "complete");
}

TEST_F(FaultTest, LightLostMidTakeFailsTheTakeNamingIt) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"shot.completed"}}});
  const std::string id = c.ok("capture.start", {{"expression", "light-midtake"}}).at("take_id");
  c.waitEvent("shot.completed", 10000);
  c.ok("sim.fault", {{"device", "leds"}, {"fault", "disconnect"}});
  const json r = c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 60}}, 70000);
  EXPECT_EQ(r.at("status"), "failed") << r.dump();
  ASSERT_TRUE(r.contains("error")) << r.dump();
  EXPECT_EQ(r.at("error").at("device"), "leds");
  EXPECT_EQ(r.at("error").at("reason"), "disconnected");
}

TEST_F(FaultTest, CameraLostMidTakeFailsAtOnceNamingIt) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"shot.completed"}}});
  const std::string id = c.ok("capture.start", {{"expression", "midtake"}}).at("take_id");
  c.waitEvent("shot.completed", 10000);
  c.ok("sim.fault", {{"device", "cam0"}, {"fault", "disconnect"}});
  const json r = c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 60}}, 70000);
  EXPECT_EQ(r.at("status"), "failed");
  ASSERT_TRUE(r.contains("error")) << r.dump();
  EXPECT_EQ(r.at("error").at("device"), "cam0");
  EXPECT_EQ(r.at("error").at("reason"), "disconnected");
  const json m = readJson(fs::path(r.at("path").get<std::string>()) / "take.json");
  EXPECT_EQ(m.at("timing").at("shots_retaken"), 0) << "a lost link is not re-shot";
  EXPECT_EQ(stateOf(c, "cam0"), "disconnected");
}

// devices.probe fires the trigger once: a camera that gives no frame for it
// (here cam1 drops the one frame) is named before any take.
TEST_F(FaultTest, DevicesProbeNamesACameraThatDoesNotExposeOnTheTrigger) {
  Conn c(daemon_->socket());
  json check = c.ok("devices.probe", json::object(), 30000).at("trigger_check");
  EXPECT_TRUE(check.at("ok").get<bool>()) << check.dump();
  c.ok("sim.fault", {{"device", "cam1"}, {"fault", "drop_frame"}, {"count", 1}});
  const std::uint64_t unexpected = c.ok("rig.status").at("counters").at("frames_unexpected");
  check = c.ok("devices.probe", json::object(), 30000).at("trigger_check");
  EXPECT_FALSE(check.at("ok").get<bool>()) << check.dump();
  ASSERT_EQ(check.at("cameras").size(), 2u) << check.dump();
  EXPECT_EQ(check.at("cameras")[0].at("id"), "cam0");
  EXPECT_TRUE(check.at("cameras")[0].at("exposed").get<bool>()) << check.dump();
  EXPECT_GE(check.at("cameras")[0].at("latency_ms").get<double>(), 0.0) << check.dump();
  EXPECT_EQ(check.at("cameras")[1].at("id"), "cam1");
  EXPECT_FALSE(check.at("cameras")[1].at("exposed").get<bool>()) << check.dump();
  const json counters = c.ok("rig.status").at("counters");
  EXPECT_EQ(counters.at("frames_unexpected"), unexpected) << "the check's frames are not unexpected";
  EXPECT_GE(counters.at("probe_frames").get<int>(), 3);
}

TEST_F(FaultTest, BadFaultRequestsGetTheDocumentedErrors) {
  Conn c(daemon_->socket());
  EXPECT_EQ(c.err("sim.fault", {{"device", "cam9"}, {"fault", "drop_frame"}}).at("code"), -32003);
  const json e = c.err("sim.fault", {{"device", "cam0"}, {"fault", "explode"}});
  EXPECT_EQ(e.at("code"), -32602);
  EXPECT_EQ(e.at("data").at("field"), "fault");
  EXPECT_EQ(c.err("sim.fault", {{"device", "cam0"}}).at("data").at("field"), "fault");
  EXPECT_EQ(c.err("sim.fault", {{"device", "cam0"}, {"fault", "drop_frame"}, {"count", -1}}).at("code"), -32602);
  EXPECT_EQ(c.err("sim.fault", {{"device", "leds"}, {"fault", "stuck"}}).at("code"), -32602);
}

}  // namespace
}  // namespace polarig::simtest
