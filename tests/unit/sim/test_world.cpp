// The World's history: light blends while settling, polarizer fractions
// while switching, stuck moves, the trigger bus.
#include <gtest/gtest.h>

#include "polarig/sim/world.h"

namespace polarig::sim {
namespace {

double weightOf(const LightState& s, const Pattern& p) {
  double w = 0;
  for (const auto& c : s.components)
    if (c.pattern == p) w += c.weight;
  return w;
}

TEST(World, StartsDarkAndCross) {
  ManualClock clock;
  World w(clock, {});
  EXPECT_DOUBLE_EQ(weightOf(w.lightAt(0), Pattern::dark()), 1.0);
  const PolarizerState p = w.polarizerAt(0);
  EXPECT_EQ(p.target, Polarization::Cross);
  EXPECT_DOUBLE_EQ(p.specular_fraction, 0.0);
  EXPECT_TRUE(p.in_position);
}

TEST(World, LightBlendsLinearlyWhileSettling) {
  ManualClock clock;
  World w(clock, {});
  w.recordPattern(Pattern::full(), {}, 100, 0);
  w.recordPattern(Pattern::gradient(0, 1), {}, 1000, 400);
  EXPECT_DOUBLE_EQ(weightOf(w.lightAt(999), Pattern::full()), 1.0);  // after the fact
  const LightState mid = w.lightAt(1100);
  EXPECT_FALSE(mid.settled);
  EXPECT_NEAR(weightOf(mid, Pattern::gradient(0, 1)), 0.25, 1e-12);
  EXPECT_NEAR(weightOf(mid, Pattern::full()), 0.75, 1e-12);
  const LightState done = w.lightAt(1400);
  EXPECT_TRUE(done.settled);
  EXPECT_DOUBLE_EQ(weightOf(done, Pattern::gradient(0, 1)), 1.0);
}

TEST(World, BlendOfBlendsKeepsEveryPattern) {
  ManualClock clock;
  World w(clock, {});
  w.recordPattern(Pattern::full(), {}, 0, 0);
  w.recordPattern(Pattern::gradient(1, 1), {}, 1000, 1000);  // half way at 1500...
  w.recordPattern(Pattern::gradient(1, -1), {}, 1500, 1000);  // ...when the next starts
  const LightState s = w.lightAt(2000);
  EXPECT_NEAR(weightOf(s, Pattern::gradient(1, -1)), 0.5, 1e-12);
  EXPECT_NEAR(weightOf(s, Pattern::gradient(1, 1)), 0.25, 1e-12);
  EXPECT_NEAR(weightOf(s, Pattern::full()), 0.25, 1e-12);
}

TEST(World, PolarizerFractionRampsOverTheSwitch) {
  ManualClock clock;
  World w(clock, {});
  w.recordMove(Polarization::Parallel, 1000, 1000, false);
  EXPECT_DOUBLE_EQ(w.polarizerAt(999).specular_fraction, 0.0);
  const PolarizerState mid = w.polarizerAt(1250);
  EXPECT_NEAR(mid.specular_fraction, 0.25, 1e-12);
  EXPECT_FALSE(mid.in_position);
  EXPECT_TRUE(w.polarizerAt(2000).in_position);
  EXPECT_DOUBLE_EQ(w.polarizerAt(2000).specular_fraction, 1.0);
  // Reversing mid-way starts from where it was.
  w.recordMove(Polarization::Cross, 3000, 1000, false);
  w.recordMove(Polarization::Parallel, 3500, 1000, false);  // from 0.5
  EXPECT_NEAR(w.polarizerAt(4000).specular_fraction, 0.75, 1e-12);
}

TEST(World, StuckMoveJamsHalfwayAndNeverArrives) {
  ManualClock clock;
  World w(clock, {});
  w.recordMove(Polarization::Parallel, 0, 1000, true);
  const PolarizerState s = w.polarizerAt(1'000'000);
  EXPECT_NEAR(s.specular_fraction, 0.5, 1e-12);
  EXPECT_FALSE(s.in_position);
}

TEST(World, MoveToTheCurrentStateIsImmediatelyInPosition) {
  ManualClock clock;
  World w(clock, {});
  w.recordMove(Polarization::Cross, 0, 1000, false);
  EXPECT_TRUE(w.polarizerAt(0).in_position);
}

TEST(World, HistoryIsBounded) {
  ManualClock clock;
  World w(clock, {});
  for (int i = 0; i < 200; ++i)
    w.recordPattern(i % 2 ? Pattern::full() : Pattern::dark(), {}, i * 10, 0);
  EXPECT_DOUBLE_EQ(weightOf(w.lightAt(1995), Pattern::full()), 1.0);
  EXPECT_DOUBLE_EQ(weightOf(w.lightAt(1985), Pattern::dark()), 1.0);
}

TEST(World, TriggerBusReachesEveryListenerUntilRemoved) {
  ManualClock clock;
  World w(clock, {});
  std::vector<TimeNs> a, b;
  const int ta = w.addTriggerListener([&](TimeNs t) { a.push_back(t); });
  w.addTriggerListener([&](TimeNs t) { b.push_back(t); });
  w.broadcastTrigger(5);
  w.removeTriggerListener(ta);
  w.broadcastTrigger(6);
  EXPECT_EQ(a, std::vector<TimeNs>{5});
  EXPECT_EQ(b, (std::vector<TimeNs>{5, 6}));
}

}  // namespace
}  // namespace polarig::sim
