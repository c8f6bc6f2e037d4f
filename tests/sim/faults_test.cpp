// Every simulated fault through sim.fault, with its documented outcome
// (docs/faults.md): transient faults re-shoot the shot and the take completes;
// a fault that outlasts the retry limit, or a lost device, fails the take with
// a reason that names the device; the daemon lives on.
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

TEST_F(FaultTest, DisconnectedCameraFailsTheTakeAndReconnectRecovers) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"device."}}});
  expectFailedNaming("cam1", "disconnect", 1);
  const json fault = c.waitEvent("device.fault", 5000);
  EXPECT_EQ(fault.value("device", ""), "cam1");
  json cam1;
  const json devices = c.ok("devices.list");
  for (const auto& d : devices.at("devices"))
    if (d.at("id") == "cam1") cam1 = d;
  EXPECT_EQ(cam1.at("state"), "disconnected");
  c.ok("sim.fault", {{"device", "cam1"}, {"fault", "reconnect"}});
  const std::string id = c.ok("capture.start", {{"expression", "after"}}).at("take_id");
  EXPECT_EQ(c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 60}}, 70000).at("status"), "complete");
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
}

TEST_F(FaultTest, DisconnectedTriggerFailsTheTakeNamingIt) { expectFailedNaming("trigger", "disconnect", 1); }
TEST_F(FaultTest, DisconnectedLightFailsTheTakeNamingIt) { expectFailedNaming("leds", "disconnect", 1); }
TEST_F(FaultTest, DisconnectedPolarizerFailsTheTakeNamingIt) {
  // The take starts in the polarizer's current state, so make it move.
  Conn c(daemon_->socket());
  expectFailedNaming("polarizer", "disconnect", 1);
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
