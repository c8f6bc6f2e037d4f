#include <gtest/gtest.h>

#include "polarig/sequencer/plan.h"
#include "stub_rig.h"

namespace polarig::sequencer {
namespace {

// The benchmark's rig: 5 ms exposure, 10 ms readout, 1 ms settle, 20 ms switch.
Latencies benchLatencies() {
  Latencies lat;
  lat.light_settle_ns = 1 * kMillisecond;
  lat.polarizer_switch_ns = 20 * kMillisecond;
  lat.trigger_to_exposure_ns = 0;
  lat.exposure_ns = 5 * kMillisecond;
  lat.readout_ns = 10 * kMillisecond;
  return lat;
}

std::vector<int> orderOf(const Plan& plan) {
  std::vector<int> order;
  for (const PlannedShot& s : plan.shots) order.push_back(s.index);
  return order;
}

TEST(PlanTest, Gradient15StartingCrossKeepsProtocolOrderWithOneSwitch) {
  const Plan plan = makePlan(test::polarizedGradient15(), benchLatencies(), Polarization::Cross);
  ASSERT_EQ(plan.shots.size(), 15u);
  EXPECT_EQ(orderOf(plan), (std::vector<int>{0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14}));
  int switches = 0;
  for (std::size_t k = 0; k < plan.shots.size(); ++k) {
    if (plan.shots[k].polarizer_moves) {
      ++switches;
      EXPECT_EQ(k, 8u);
    }
  }
  EXPECT_EQ(switches, 1);
  // Shot 0: settle only. Then every 15 ms (readout-bound), the switch costs 25.
  EXPECT_EQ(plan.shots[0].setup_offset_ns, 0);
  EXPECT_EQ(plan.shots[0].trigger_offset_ns, 1 * kMillisecond);
  EXPECT_EQ(plan.shots[1].setup_offset_ns, 6 * kMillisecond);  // shot 0's exposure end
  EXPECT_EQ(plan.shots[1].trigger_offset_ns, 16 * kMillisecond);
  EXPECT_EQ(plan.shots[7].trigger_offset_ns, 106 * kMillisecond);
  EXPECT_EQ(plan.shots[8].setup_offset_ns, 111 * kMillisecond);
  EXPECT_EQ(plan.shots[8].trigger_offset_ns, 131 * kMillisecond);
  EXPECT_EQ(plan.shots[14].trigger_offset_ns, 221 * kMillisecond);
  EXPECT_EQ(plan.duration_ns, 236 * kMillisecond);
  EXPECT_EQ(plan.start_state, Polarization::Cross);
  EXPECT_EQ(plan.end_state, Polarization::Parallel);
}

TEST(PlanTest, Gradient15StartingParallelStartsInParallelWithOneSwitch) {
  const Plan plan = makePlan(test::polarizedGradient15(), benchLatencies(), Polarization::Parallel);
  ASSERT_EQ(plan.shots.size(), 15u);
  EXPECT_EQ(orderOf(plan), (std::vector<int>{8, 9, 10, 11, 12, 13, 14, 0, 1, 2, 3, 4, 5, 6, 7}));
  EXPECT_EQ(plan.shots[0].spec.polarization, Polarization::Parallel);
  EXPECT_FALSE(plan.shots[0].polarizer_moves);
  int switches = 0;
  for (const PlannedShot& s : plan.shots) switches += s.polarizer_moves ? 1 : 0;
  EXPECT_EQ(switches, 1);
  EXPECT_TRUE(plan.shots[7].polarizer_moves);  // dark/cross, after the parallel group
  EXPECT_EQ(plan.shots[6].trigger_offset_ns, 91 * kMillisecond);
  EXPECT_EQ(plan.shots[7].trigger_offset_ns, 116 * kMillisecond);
  EXPECT_EQ(plan.duration_ns, 236 * kMillisecond);
  EXPECT_EQ(plan.start_state, Polarization::Parallel);
  EXPECT_EQ(plan.end_state, Polarization::Cross);
}

TEST(PlanTest, KeepOrderStartsWithASwitchAndSwitchesBack) {
  const Plan plan =
      makePlan(test::polarizedGradient15(), benchLatencies(), Polarization::Parallel, true);
  EXPECT_EQ(orderOf(plan), (std::vector<int>{0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14}));
  EXPECT_TRUE(plan.shots[0].polarizer_moves);
  EXPECT_EQ(plan.shots[0].trigger_offset_ns, 20 * kMillisecond);
  EXPECT_TRUE(plan.shots[8].polarizer_moves);
  EXPECT_EQ(plan.duration_ns, (20 + 105 + 25 + 90 + 15) * kMillisecond);
}

TEST(PlanTest, StepTimingWaitsForExposureStartNotThePulse) {
  Latencies lat = benchLatencies();
  lat.trigger_to_exposure_ns = 3 * kMillisecond;
  // First shot: the pulse may go out before the light settles, as long as
  // the exposure starts after; never before the setup itself.
  StepTiming first = stepTiming(lat, nullptr, 0, false, 1000 * kMillisecond);
  EXPECT_EQ(first.setup_ns, 1000 * kMillisecond);
  EXPECT_EQ(first.trigger_ns, 1000 * kMillisecond);
  first = stepTiming(lat, nullptr, 0, true, 1000 * kMillisecond);
  EXPECT_EQ(first.trigger_ns, 1017 * kMillisecond);
  // Next shot: setup at the previous exposure end (trigger + t2e + exposure).
  PlannedShot prev;
  const StepTiming next = stepTiming(lat, &prev, 50 * kMillisecond, false, 0);
  EXPECT_EQ(next.setup_ns, 58 * kMillisecond);
  // Cameras take the pulse once read out: 50 + 3 (t2e) + 5 + 10.
  EXPECT_EQ(next.trigger_ns, 68 * kMillisecond);
  // A long settle binds instead of the readout: 58 + 15 - 3.
  lat.light_settle_ns = 15 * kMillisecond;
  EXPECT_EQ(stepTiming(lat, &prev, 50 * kMillisecond, false, 0).trigger_ns, 70 * kMillisecond);
}

TEST(PlanTest, ToJsonGivesOrderOffsetsDurationAndStates) {
  const Plan plan = makePlan(test::polarizedGradient15(), benchLatencies(), Polarization::Parallel);
  const nlohmann::json j = plan.toJson();
  EXPECT_EQ(j["order"].size(), 15u);
  EXPECT_EQ(j["order"][0], 8);
  EXPECT_DOUBLE_EQ(j["duration_ms"].get<double>(), 236.0);
  EXPECT_EQ(j["start_state"], "parallel");
  EXPECT_EQ(j["end_state"], "cross");
  EXPECT_EQ(j["shots"][7]["pattern"], "dark");
  EXPECT_EQ(j["shots"][7]["polarizer_moves"], true);
  EXPECT_DOUBLE_EQ(j["shots"][7]["trigger_ms"].get<double>(), 116.0);
}

TEST(PlanTest, LatenciesOfTakesTheWorstCamera) {
  test::StubWorld world(SteadyClock::instance());
  test::StubTimings t;
  t.readout_ns = 4 * kMillisecond;  // cam1 reads out in 4 ms, cam0 in 2
  auto rig = test::buildStubRig(world, t);
  ASSERT_TRUE(rig);
  const Latencies lat = latenciesOf(*rig);
  EXPECT_EQ(lat.readout_ns, 4 * kMillisecond);
  EXPECT_EQ(lat.exposure_ns, t.exposure_ns);
  EXPECT_EQ(lat.light_settle_ns, t.settle_ns);
  EXPECT_EQ(lat.polarizer_switch_ns, t.switch_ns);
}

}  // namespace
}  // namespace polarig::sequencer
