#include "take_results.h"

#include <gtest/gtest.h>

namespace polarig::daemon {
namespace {

using nlohmann::json;

TEST(TakeResults, WaitersAreAnsweredOnceByTheEndOrByTheTimeout) {
  TakeResults r;
  int answered = 0;
  const auto k1 = r.wait("001-a", [&](Result<json>) { ++answered; });
  const auto k2 = r.wait("001-a", [&](Result<json>) { ++answered; });
  r.wait("002-b", [&](Result<json>) { ++answered; });
  EXPECT_EQ(r.waiting(), 3u);
  EXPECT_TRUE(r.find("001-a").is_null());

  Answer early = r.timedOut("001-a", k1);  // k1 times out first
  ASSERT_TRUE(early);
  early(json());
  auto waiters = r.ended("001-a", {{"status", "complete"}});
  ASSERT_EQ(waiters.size(), 1u);  // only k2 is left
  for (auto& a : waiters) a(json());
  EXPECT_FALSE(r.timedOut("001-a", k2));  // answered by the end: its time-out does nothing
  EXPECT_EQ(answered, 2);
  EXPECT_EQ(r.find("001-a").at("status"), "complete");
  EXPECT_EQ(r.waiting(), 1u);  // 002-b still waits
}

TEST(TakeResults, KeepsOnlyTheLastResultsAndTheirQc) {
  TakeResults r(3);
  for (int i = 1; i <= 5; ++i) r.ended("00" + std::to_string(i), {{"n", i}});
  EXPECT_TRUE(r.find("001").is_null());
  EXPECT_TRUE(r.find("002").is_null());
  EXPECT_EQ(r.find("005").at("n"), 5);
  r.setQc("004", {{"state", "done"}});
  r.setQc("001", {{"state", "done"}});  // forgotten: nothing to update
  EXPECT_EQ(r.find("004").at("qc").at("state"), "done");
  EXPECT_TRUE(r.find("001").is_null());
  r.ended("005", {{"n", 50}});  // the same take again replaces, does not count twice
  r.ended("006", {{"n", 6}});
  EXPECT_EQ(r.find("004").at("n"), 4);
  EXPECT_EQ(r.find("005").at("n"), 50);
}

}  // namespace
}  // namespace polarig::daemon
