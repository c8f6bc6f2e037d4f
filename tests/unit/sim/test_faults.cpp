// Fault injection, per role, as config keys and at run time.
#include <gtest/gtest.h>

#include <thread>

#include "sim_rig.h"

namespace polarig::sim {
namespace {

using test::SimRig;

std::uint64_t counter(SimRig& r, drivers::Device& d, const std::string& name) {
  const auto c = r.counters(d);
  return c.contains(name) ? c[name].get<std::uint64_t>() : 0;
}

// Fires and advances past the frame's due time; returns frames that arrived.
std::size_t fireExpectingNothing(SimRig& r) {
  EXPECT_TRUE(r.trig().fire().ok());
  r.clock.advance(r.frameDelay());
  r.settleRealTime();
  return r.takeFrames().size();
}

TEST(SimFaults, FaultsThatDoNotApplyAreInvalidParams) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  const struct {
    drivers::Device* d;
    const char* fault;
    const char* kind;
  } cases[] = {{&r.cam(), "stuck", "camera"},
               {&r.light(), "drop_frame", "light"},
               {&r.pol(), "corrupt_frame", "polarizer"},
               {&r.trig(), "slow", "trigger"}};
  for (const auto& c : cases) {
    Status st = c.d->injectFault(c.fault, 1);
    ASSERT_FALSE(st.ok());
    EXPECT_EQ(st.error().code, ErrorCode::InvalidParams);
    EXPECT_EQ(st.error().message,
              std::string("fault ") + c.fault + " does not apply to a " + c.kind);
  }
  EXPECT_FALSE(r.cam().injectFault("drop_frame", -1).ok());
}

TEST(SimFaults, CameraDropFrame) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  ASSERT_TRUE(r.cam().injectFault("drop_frame", 2).ok());
  EXPECT_EQ(fireExpectingNothing(r), 0u);
  EXPECT_EQ(fireExpectingNothing(r), 0u);
  EXPECT_EQ(r.fireAndCollect().size(), 1u);
  EXPECT_EQ(counter(r, r.cam(), "frames_dropped_fault"), 2u);
  EXPECT_EQ(counter(r, r.cam(), "faults_applied_drop_frame"), 2u);
  EXPECT_EQ(counter(r, r.cam(), "faults_applied"), 2u);
}

TEST(SimFaults, CameraDropFrameFromConfig) {
  SimRig r(nlohmann::json{{"faults", {{"drop_frame", 1}}}});
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  EXPECT_EQ(fireExpectingNothing(r), 0u);
  EXPECT_EQ(r.fireAndCollect().size(), 1u);
}

TEST(SimFaults, CameraCorruptFrame) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  ASSERT_TRUE(r.cam().injectFault("corrupt_frame", 1).ok());
  auto f = r.fireAndCollect();
  ASSERT_EQ(f.size(), 1u);
  EXPECT_EQ(f[0].status, drivers::FrameStatus::Corrupt);
  double vmax = 0;
  cv::minMaxLoc(test::toFloat(f[0]), nullptr, &vmax);
  EXPECT_GT(vmax, 4095.0);  // garbage: not even within the bit depth
  EXPECT_EQ(r.fireAndCollect()[0].status, drivers::FrameStatus::Ok);
  EXPECT_EQ(r.counters(r.cam())["frames_corrupt"], 1);  // the wrapper's count
}

TEST(SimFaults, CameraTimeoutDeliversLate) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  ASSERT_TRUE(r.cam().injectFault("timeout", 1).ok());
  EXPECT_EQ(fireExpectingNothing(r), 0u);
  const auto m = r.model();
  r.clock.advance(10 * (m.exposure_ns + m.readout_ns) + 500 * kMillisecond);
  ASSERT_TRUE(r.waitFrames(1));
  auto f = r.takeFrames();
  EXPECT_GE(f[0].delivered_ns - f[0].timestamp_ns, 10 * (m.exposure_ns + m.readout_ns) + 500 * kMillisecond);
}

TEST(SimFaults, CameraSlowReadout) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  ASSERT_TRUE(r.cam().injectFault("slow", 1).ok());
  EXPECT_EQ(fireExpectingNothing(r), 0u);
  // Still reading out: a trigger now is ignored.
  ASSERT_TRUE(r.trig().fire().ok());
  EXPECT_EQ(counter(r, r.cam(), "triggers_ignored"), 1u);
  r.clock.advance(9 * r.model().readout_ns);
  ASSERT_TRUE(r.waitFrames(1));
  r.takeFrames();
  EXPECT_EQ(r.fireAndCollect().size(), 1u);  // back to normal speed
}

TEST(SimFaults, CameraDisconnectAndReconnect) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  ASSERT_TRUE(r.cam().injectFault("disconnect", 1).ok());
  EXPECT_EQ(fireExpectingNothing(r), 0u);
  drivers::TakeContext ctx;
  ctx.patterns = {Pattern::full()};
  ctx.leds = r.leds;
  Status st = r.cam().prepareTake(ctx);
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "disconnected");
  EXPECT_EQ(r.cam().state(), drivers::DeviceState::Disconnected);
  EXPECT_FALSE(r.cam().recover().ok());
  EXPECT_GE(counter(r, r.cam(), "triggers_while_disconnected"), 1u);
  ASSERT_TRUE(r.cam().injectFault("reconnect", 1).ok());
  EXPECT_TRUE(r.cam().recover().ok());
  EXPECT_EQ(r.cam().state(), drivers::DeviceState::Ok);
  EXPECT_EQ(r.fireAndCollect().size(), 1u);
}

TEST(SimFaults, LightTimeoutAndDisconnect) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  ASSERT_TRUE(r.light().injectFault("timeout", 1).ok());
  Status st = r.light().setPattern(Pattern::full());
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "timeout");
  EXPECT_EQ(st.error().device, "light");
  EXPECT_EQ(r.light().state(), drivers::DeviceState::Fault);
  EXPECT_TRUE(r.light().setPattern(Pattern::full()).ok());  // transient
  EXPECT_EQ(r.light().state(), drivers::DeviceState::Ok);

  ASSERT_TRUE(r.light().injectFault("disconnect", 1).ok());
  EXPECT_FALSE(r.light().setPattern(Pattern::dark()).ok());
  EXPECT_EQ(r.light().state(), drivers::DeviceState::Disconnected);
  ASSERT_TRUE(r.light().injectFault("reconnect", 1).ok());
  EXPECT_TRUE(r.light().recover().ok());
  EXPECT_TRUE(r.light().setPattern(Pattern::dark()).ok());
}

TEST(SimFaults, SlowLightIsSeenUnsettled) {
  SimRig r(test::noiselessParams());
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::dark(), Pattern::full()});
  const auto dark = test::toFloat(r.shoot(Pattern::dark(), Polarization::Cross)[0]);
  const auto full = test::toFloat(r.shoot(Pattern::full(), Polarization::Cross)[0]);
  ASSERT_TRUE(r.light().injectFault("slow", 1).ok());
  ASSERT_TRUE(r.light().setPattern(Pattern::dark()).ok());
  // Settled after 2 ms normally, 20 ms when slow: fire at 5 ms.
  r.clock.advance(5 * kMillisecond - r.model().trigger_to_exposure_ns);
  const auto blend = test::toFloat(r.fireAndCollect()[0]);
  const double f = (cv::sum(blend)[0] - cv::sum(dark)[0]) / (cv::sum(full)[0] - cv::sum(dark)[0]);
  EXPECT_NEAR(f, 0.75, 0.01);  // 25 % of the way from full to dark
  EXPECT_EQ(r.counters(r.cam())["frames_light_unsettled"], 1);
  EXPECT_EQ(counter(r, r.light(), "faults_applied_slow"), 1u);
}

TEST(SimFaults, PolarizerStuckNeverArrivesAndShowsWrongPixels) {
  SimRig r(test::noiselessParams());
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  const auto cross = test::toFloat(r.shoot(Pattern::full(), Polarization::Cross)[0]);
  const auto par = test::toFloat(r.shoot(Pattern::full(), Polarization::Parallel)[0]);
  ASSERT_TRUE(r.shoot(Pattern::full(), Polarization::Cross).size() == 1);
  ASSERT_TRUE(r.pol().injectFault("stuck", 1).ok());
  ASSERT_TRUE(r.pol().moveTo(Polarization::Parallel).ok());
  r.clock.advance(100 * test::kSwitch);
  auto reading = r.pol().read();
  ASSERT_TRUE(reading.ok());
  EXPECT_FALSE(reading->in_position);
  EXPECT_EQ(reading->target, Polarization::Parallel);
  const auto stuck = test::toFloat(r.fireAndCollect()[0]);
  const double f = cv::sum(stuck - cross)[0] / cv::sum(par - cross)[0];
  EXPECT_NEAR(f, 0.5, 0.02);
  // The next move works again.
  ASSERT_TRUE(r.pol().moveTo(Polarization::Parallel).ok());
  r.clock.advance(test::kSwitch);
  EXPECT_TRUE(r.pol().read()->in_position);
}

TEST(SimFaults, PolarizerTimeoutSlowAndDisconnect) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  ASSERT_TRUE(r.pol().injectFault("timeout", 1).ok());
  auto bad = r.pol().read();
  ASSERT_FALSE(bad.ok());
  EXPECT_EQ(bad.error().reason, "timeout");
  EXPECT_TRUE(r.pol().read().ok());

  ASSERT_TRUE(r.pol().injectFault("slow", 1).ok());
  ASSERT_TRUE(r.pol().moveTo(Polarization::Parallel).ok());
  r.clock.advance(test::kSwitch + kMillisecond);
  EXPECT_FALSE(r.pol().read()->in_position);
  r.clock.advance(9 * test::kSwitch);
  EXPECT_TRUE(r.pol().read()->in_position);

  ASSERT_TRUE(r.pol().injectFault("disconnect", 1).ok());
  EXPECT_FALSE(r.pol().moveTo(Polarization::Cross).ok());
  EXPECT_EQ(r.pol().state(), drivers::DeviceState::Disconnected);
  ASSERT_TRUE(r.pol().injectFault("reconnect", 1).ok());
  EXPECT_TRUE(r.pol().recover().ok());
  EXPECT_TRUE(r.pol().moveTo(Polarization::Cross).ok());
}

TEST(SimFaults, TriggerTimeoutDropPulseAndDisconnect) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  ASSERT_TRUE(r.trig().injectFault("timeout", 1).ok());
  auto t = r.trig().fire();
  ASSERT_FALSE(t.ok());
  EXPECT_EQ(t.error().reason, "timeout");
  r.clock.advance(r.frameDelay());
  r.settleRealTime();
  EXPECT_EQ(r.frameCount(), 0u);

  ASSERT_TRUE(r.trig().injectFault("drop_pulse", 1).ok());
  EXPECT_EQ(fireExpectingNothing(r), 0u);  // fire() succeeds, no camera sees it

  ASSERT_TRUE(r.trig().injectFault("disconnect", 1).ok());
  EXPECT_FALSE(r.trig().fire().ok());
  EXPECT_EQ(r.trig().state(), drivers::DeviceState::Disconnected);
  ASSERT_TRUE(r.trig().injectFault("reconnect", 1).ok());
  EXPECT_TRUE(r.trig().recover().ok());
  EXPECT_EQ(r.fireAndCollect().size(), 1u);
  EXPECT_EQ(counter(r, r.trig(), "faults_applied"), 4u);  // timeout, drop, disconnect, reconnect
}

}  // namespace
}  // namespace polarig::sim
