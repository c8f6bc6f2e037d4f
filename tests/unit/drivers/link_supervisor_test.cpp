// The link supervisor on a manual clock: a lost link is noticed in one pass,
// reconnects are tried with doubling backoff up to its bound, never while a
// take runs, and a device that answers again is `ok` with its recoveries
// counted.
#include "polarig/drivers/link_supervisor.h"

#include <atomic>

#include <gtest/gtest.h>

#include "polarig/drivers/light.h"

namespace polarig::drivers {
namespace {

// A light whose link the test pulls and restores.
class FakeLinkBackend final : public LightBackend {
 public:
  std::atomic<bool> down{false};          // what disconnected() says
  std::atomic<bool> answers{false};       // recover() reconnects
  std::atomic<int> recover_calls{0};

  Status open() override { return {}; }
  void close() override {}
  Status recover() override {
    ++recover_calls;
    if (!answers) return deviceError("light0", "disconnected", "light0 does not answer");
    down = false;
    return {};
  }
  bool disconnected() const override { return down; }
  Status setPattern(const Pattern&, const std::vector<float>&) override { return {}; }
};

class LinkSupervisorTest : public ::testing::Test {
 protected:
  void SetUp() override {
    auto backend = std::make_unique<FakeLinkBackend>();
    link_ = backend.get();
    light_ = std::make_unique<Light>("light0", "fake", DeviceTiming{}, std::move(backend),
                                     std::vector<Vec3>{{0, 0, 1}});
    ASSERT_TRUE(light_->open());
    options_.poll_ns = 100 * kMillisecond;
    options_.first_retry_ns = 250 * kMillisecond;
    options_.max_retry_ns = 1 * kSecond;
  }
  // Passes of the supervisor every poll period until `until` after the start.
  void runUntil(LinkSupervisor& s, TimeNs until) {
    while (clock_.now() < kStart + until) {
      clock_.advance(options_.poll_ns);
      s.checkOnce();
    }
  }

  static constexpr TimeNs kStart = 10 * kSecond;  // a steady clock is never near 0
  ManualClock clock_{kStart};
  LinkSupervisorOptions options_;
  FakeLinkBackend* link_ = nullptr;
  std::unique_ptr<Light> light_;
  std::atomic<bool> may_recover_{true};
};

TEST_F(LinkSupervisorTest, ALostLinkIsNoticedInOnePass) {
  LinkSupervisor s({light_.get()}, options_, [this] { return may_recover_.load(); }, clock_);
  s.checkOnce();
  EXPECT_EQ(light_->state(), DeviceState::Ok);
  link_->down = true;
  s.checkOnce();
  EXPECT_EQ(light_->state(), DeviceState::Disconnected);
  EXPECT_EQ(link_->recover_calls, 0) << "no reconnect before first_retry";
}

TEST_F(LinkSupervisorTest, ReconnectsBackOffByDoublingUpToTheBound) {
  LinkSupervisor s({light_.get()}, options_, [this] { return may_recover_.load(); }, clock_);
  link_->down = true;
  s.checkOnce();  // noticed at t = 0
  // First attempt 0.25 s after the loss, then gaps of 0.5 s, 1 s, 1 s ...
  // (each rounded up to the next pass, every 0.1 s): at 0.3, 0.8, 1.8, 2.8 s.
  runUntil(s, 200 * kMillisecond);
  EXPECT_EQ(link_->recover_calls, 0);
  runUntil(s, 300 * kMillisecond);
  EXPECT_EQ(link_->recover_calls, 1);
  runUntil(s, 700 * kMillisecond);
  EXPECT_EQ(link_->recover_calls, 1);
  runUntil(s, 800 * kMillisecond);
  EXPECT_EQ(link_->recover_calls, 2);
  runUntil(s, 1700 * kMillisecond);
  EXPECT_EQ(link_->recover_calls, 2);
  runUntil(s, 1800 * kMillisecond);
  EXPECT_EQ(link_->recover_calls, 3);
  runUntil(s, 6000 * kMillisecond);
  EXPECT_EQ(link_->recover_calls, 7) << "the gap stays at max_retry (1 s)";
  EXPECT_EQ(light_->state(), DeviceState::Disconnected);
  EXPECT_EQ(light_->counters().get("reconnect_attempts"), 7u);
}

TEST_F(LinkSupervisorTest, NoReconnectWhileATakeRunsThenAtOnce) {
  LinkSupervisor s({light_.get()}, options_, [this] { return may_recover_.load(); }, clock_);
  link_->down = true;
  link_->answers = true;
  may_recover_ = false;  // a take is running
  s.checkOnce();
  runUntil(s, 5 * kSecond);
  EXPECT_EQ(link_->recover_calls, 0);
  EXPECT_EQ(light_->state(), DeviceState::Disconnected);
  may_recover_ = true;  // the take ended
  runUntil(s, 5 * kSecond + options_.poll_ns);
  EXPECT_EQ(link_->recover_calls, 1);
  EXPECT_EQ(light_->state(), DeviceState::Ok);
  EXPECT_EQ(light_->counters().get("auto_recoveries"), 1u);
}

TEST_F(LinkSupervisorTest, ADeviceThatAnswersAgainIsOkAndTheBackoffStartsOver) {
  LinkSupervisor s({light_.get()}, options_, [this] { return may_recover_.load(); }, clock_);
  link_->down = true;
  s.checkOnce();
  runUntil(s, 3 * kSecond);  // backoff grown to the bound
  const int before = link_->recover_calls;
  ASSERT_GE(before, 3);
  link_->answers = true;
  runUntil(s, 4100 * kMillisecond);
  EXPECT_EQ(light_->state(), DeviceState::Ok);
  EXPECT_EQ(link_->recover_calls, before + 1);
  // Lost again: the first retry is first_retry again, not the grown backoff.
  link_->answers = false;
  link_->down = true;
  const TimeNs lost = clock_.now() - kStart + options_.poll_ns;
  runUntil(s, lost);
  runUntil(s, lost + options_.first_retry_ns + options_.poll_ns);
  EXPECT_EQ(link_->recover_calls, before + 2);
}

TEST_F(LinkSupervisorTest, AClosedDeviceIsLeftAlone) {
  LinkSupervisor s({light_.get()}, options_, [this] { return may_recover_.load(); }, clock_);
  light_->close();
  link_->down = true;
  runUntil(s, 3 * kSecond);
  EXPECT_EQ(link_->recover_calls, 0);
  EXPECT_EQ(light_->state(), DeviceState::Closed);
}

}  // namespace
}  // namespace polarig::drivers
