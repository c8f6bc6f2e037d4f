#include "rig_lock.h"

#include <gtest/gtest.h>

namespace polarig::daemon {
namespace {

using nlohmann::json;

TEST(RigLock, OneOwnerAtATimeAndOnlyItsKeyPasses) {
  RigLock lock;
  EXPECT_FALSE(lock.check(json::object()));  // unlocked: everything passes
  auto got = lock.acquire("console");
  ASSERT_TRUE(got);
  const std::string key = got.value().at("lock_key");
  EXPECT_EQ(key.size(), 32u);
  EXPECT_EQ(lock.owner(), "console");

  auto again = lock.acquire("console");  // the same owner too
  ASSERT_FALSE(again);
  EXPECT_EQ(again.error().code, ErrorCode::Locked);

  EXPECT_FALSE(lock.check({{"lock_key", key}}));
  for (const json& p : {json::object(), json{{"lock_key", "0"}}, json{{"lock_key", 5}}, json(nullptr)}) {
    auto refused = lock.check(p);
    ASSERT_TRUE(refused) << p.dump();
    EXPECT_EQ(refused->reason, "locked");
    EXPECT_NE(refused->message.find("console"), std::string::npos);
  }

  auto wrong = lock.release("nope");
  ASSERT_FALSE(wrong);
  EXPECT_EQ(wrong.error().code, ErrorCode::Locked);
  ASSERT_TRUE(lock.release(key));
  EXPECT_FALSE(lock.owner());
  auto none = lock.release(key);
  ASSERT_FALSE(none);
  EXPECT_EQ(none.error().reason, "not_locked");
  auto next = lock.acquire("script");
  ASSERT_TRUE(next);
  EXPECT_NE(next.value().at("lock_key"), key);
}

}  // namespace
}  // namespace polarig::daemon
