#include "command_queue.h"

#include <gtest/gtest.h>

#include <condition_variable>
#include <future>
#include <mutex>
#include <vector>

namespace polarig::daemon {
namespace {

using nlohmann::json;

// Holds the command thread until released, so the tests fill the queue.
struct Gate {
  std::mutex m;
  std::condition_variable cv;
  bool open = false;
  bool entered = false;
  void wait() {
    std::unique_lock lk(m);
    entered = true;
    cv.notify_all();
    cv.wait_for(lk, std::chrono::seconds(10), [&] { return open; });
  }
  void waitEntered() {
    std::unique_lock lk(m);
    cv.wait_for(lk, std::chrono::seconds(10), [&] { return entered; });
  }
  void release() {
    std::lock_guard lk(m);
    open = true;
    cv.notify_all();
  }
};

struct Answers {
  std::mutex m;
  std::condition_variable cv;
  std::vector<Result<json>> got;
  Answer answer() {
    return [this](Result<json> r) {
      std::lock_guard lk(m);
      got.push_back(std::move(r));
      cv.notify_all();
    };
  }
  bool waitFor(std::size_t n) {
    std::unique_lock lk(m);
    return cv.wait_for(lk, std::chrono::seconds(10), [&] { return got.size() >= n; });
  }
};

TEST(CommandQueue, RunsCommandsInArrivalOrderAndAnswersEach) {
  std::vector<int> order;  // command thread only
  int after = 0;
  CommandQueue q(16, [&] { ++after; });
  Answers a;
  for (int i = 0; i < 10; ++i)
    q.submit(Command([&order, i]() -> Result<json> {
               order.push_back(i);
               return json(i);
             }),
             a.answer());
  ASSERT_TRUE(a.waitFor(10));
  q.close();
  EXPECT_EQ(order, (std::vector<int>{0, 1, 2, 3, 4, 5, 6, 7, 8, 9}));
  for (int i = 0; i < 10; ++i) EXPECT_EQ(a.got[static_cast<std::size_t>(i)].value(), json(i));
  EXPECT_EQ(after, 10);
}

TEST(CommandQueue, ParameterErrorsAreAnsweredAtOnceWhileTheThreadIsBusy) {
  Gate gate;
  CommandQueue q(4);
  Answers slow, bad;
  q.submit(Command([&]() -> Result<json> {
             gate.wait();
             return json("slow");
           }),
           slow.answer());
  gate.waitEntered();
  q.submit(Result<Command>(paramError("x", "missing", "x is required")), bad.answer());
  // Answered on this thread, before the busy command finished.
  ASSERT_EQ(bad.got.size(), 1u);
  EXPECT_EQ(bad.got[0].error().reason, "missing");
  EXPECT_TRUE(slow.got.empty());
  gate.release();
  ASSERT_TRUE(slow.waitFor(1));
}

TEST(CommandQueue, RefusesBeyondTheBoundAndCountsIt) {
  Gate gate;
  CommandQueue q(3);
  Answers a;
  auto blocking = [&]() -> Result<json> {
    gate.wait();
    return json(1);
  };
  q.submit(Command(blocking), a.answer());
  gate.waitEntered();  // running: no longer waiting
  for (int i = 0; i < 3; ++i) q.submit(Command([]() -> Result<json> { return json(2); }), a.answer());
  EXPECT_EQ(q.waiting(), 3u);
  q.submit(Command([]() -> Result<json> { return json(3); }), a.answer());
  ASSERT_EQ(a.got.size(), 1u);  // the refusal, at once
  EXPECT_EQ(a.got[0].error().reason, "busy");
  EXPECT_EQ(q.refused(), 1u);
  gate.release();
  ASSERT_TRUE(a.waitFor(5));
  for (std::size_t i = 1; i < 5; ++i) EXPECT_TRUE(a.got[i]) << i;
}

TEST(CommandQueue, CloseRunsWhatIsQueuedThenRefuses) {
  Gate gate;
  CommandQueue q(8);
  Answers a;
  q.submit(Command([&]() -> Result<json> {
             gate.wait();
             return json(1);
           }),
           a.answer());
  gate.waitEntered();
  q.submit(Command([]() -> Result<json> { return json(2); }), a.answer());
  auto closed = std::async(std::launch::async, [&] { q.close(); });
  gate.release();
  closed.get();
  ASSERT_EQ(a.got.size(), 2u);
  EXPECT_TRUE(a.got[0]);
  EXPECT_TRUE(a.got[1]);
  q.submit(Command([]() -> Result<json> { return json(3); }), a.answer());
  ASSERT_EQ(a.got.size(), 3u);
  EXPECT_EQ(a.got[2].error().reason, "busy");
}

}  // namespace
}  // namespace polarig::daemon
