// The queue, hold, pause and resume logic on a stub host: no devices, disk
// or threads, every take started and ended by the test.
#include "capture_flow.h"

#include <gtest/gtest.h>

namespace polarig::daemon {
namespace {

using sequencer::StopRequest;
using sequencer::TakeStatus;

class StubHost final : public FlowHost {
 public:
  CaptureFlow* flow = nullptr;
  std::vector<QueueItem> started;
  std::vector<StopRequest> stops;
  std::vector<std::pair<std::string, json>> events;
  int darkened = 0;
  bool session = true;
  bool devices_ok = true;
  std::optional<Error> refuse_start;

  Result<json> startTake(const QueueItem& item) override {
    if (refuse_start) return *refuse_start;
    started.push_back(item);
    const std::string id = "t" + std::to_string(started.size());
    flow->takeStarting(id, item);
    return json{{"take_id", id}};
  }
  void stopTake(StopRequest kind) override { stops.push_back(kind); }
  void darken() override { ++darkened; }
  bool sessionOpen() const override { return session; }
  bool devicesOk() const override { return devices_ok; }
  void publish(const std::string& type, json fields) override { events.emplace_back(type, std::move(fields)); }

  std::vector<std::string> queueReasons() const {
    std::vector<std::string> out;
    for (const auto& [type, f] : events)
      if (type == "queue.changed") out.push_back(f.value("reason", ""));
    return out;
  }
  std::string lastTake() const { return "t" + std::to_string(started.size()); }
};

class CaptureFlowTest : public ::testing::Test {
 protected:
  CaptureFlowTest() { host_.flow = &flow_; }
  QueueItem item(const std::string& expression, bool hold = false, const std::string& prompt = "") {
    return QueueItem{"", expression, "polarized-gradient-15", hold, prompt};
  }
  // A take ends and the command thread does what follows.
  void end(TakeStatus st) {
    flow_.takeEnded(host_.lastTake(), st);
    flow_.afterTake();
  }
  StubHost host_;
  CaptureFlow flow_{host_};
};

TEST_F(CaptureFlowTest, QueueRunsItsItemsInOrderThenFinishes) {
  ASSERT_TRUE(flow_.queueAdd({item("a"), item("b")}, std::nullopt));
  EXPECT_TRUE(host_.started.empty());  // added, not started
  auto r = flow_.queueStart();
  ASSERT_TRUE(r);
  ASSERT_EQ(host_.started.size(), 1u);
  EXPECT_EQ(host_.started[0].expression, "a");
  EXPECT_EQ(host_.started[0].item_id, "q1");
  EXPECT_EQ(flow_.state(), RigState::Capturing);
  EXPECT_EQ(flow_.snapshot().at("queue").at("items"), 1);
  end(TakeStatus::Complete);
  ASSERT_EQ(host_.started.size(), 2u);
  EXPECT_EQ(host_.started[1].expression, "b");
  end(TakeStatus::Complete);
  EXPECT_EQ(flow_.state(), RigState::Idle);
  EXPECT_EQ(host_.queueReasons(),
            (std::vector<std::string>{"added", "started", "started_item", "started_item", "finished"}));
  EXPECT_EQ(flow_.snapshot().at("queue").at("running"), false);
}

TEST_F(CaptureFlowTest, HoldItemWaitsForContinueWithItsPrompt) {
  ASSERT_TRUE(flow_.queueAdd({item("smile", true, "Big smile")}, std::nullopt));
  ASSERT_TRUE(flow_.queueStart());
  EXPECT_TRUE(host_.started.empty());
  EXPECT_EQ(flow_.state(), RigState::Holding);
  EXPECT_EQ(flow_.snapshot().at("queue").at("holding").at("prompt"), "Big smile");
  bool told = false;
  for (const auto& [type, f] : host_.events)
    if (type == "queue.holding") told = f.at("prompt") == "Big smile" && f.at("expression") == "smile";
  EXPECT_TRUE(told);
  EXPECT_EQ(flow_.refuseStart(false)->reason, "busy");
  auto c = flow_.queueContinue();
  ASSERT_TRUE(c) << c.error().message;
  EXPECT_EQ(c.value().at("item_id"), "q1");
  ASSERT_EQ(host_.started.size(), 1u);
  EXPECT_EQ(flow_.queueContinue().error().reason, "not_holding");
}

TEST_F(CaptureFlowTest, ImmediatePauseRetakesTheInterruptedExpressionOnResume) {
  ASSERT_TRUE(flow_.queueAdd({item("a", true, "ready?"), item("b")}, std::nullopt));
  ASSERT_TRUE(flow_.queueStart());
  ASSERT_TRUE(flow_.queueContinue());
  ASSERT_TRUE(flow_.pause("immediate"));
  EXPECT_EQ(host_.stops, (std::vector<StopRequest>{StopRequest::AfterShot}));
  EXPECT_EQ(flow_.pause("deferred").value().at("state"), "paused");  // already paused: no change
  end(TakeStatus::Interrupted);
  EXPECT_EQ(flow_.state(), RigState::Paused);
  EXPECT_EQ(host_.started.size(), 1u);  // nothing starts while paused
  EXPECT_EQ(flow_.refuseStart(false)->reason, "busy");
  EXPECT_EQ(flow_.refuseSessionClose()->reason, "busy");
  auto r = flow_.resume();
  ASSERT_TRUE(r);
  EXPECT_TRUE(r.value().contains("retake"));
  ASSERT_EQ(host_.started.size(), 2u);
  EXPECT_EQ(host_.started[1].expression, "a");
  EXPECT_FALSE(host_.started[1].hold);  // resumed explicitly: no second prompt
  end(TakeStatus::Complete);
  ASSERT_EQ(host_.started.size(), 3u);  // then the queue goes on
  EXPECT_EQ(host_.started[2].expression, "b");
}

TEST_F(CaptureFlowTest, ImmediatePauseOfATakeThatCompletedAnywayNeedsNoRetake) {
  ASSERT_TRUE(flow_.queueAdd({item("a"), item("b")}, std::nullopt));
  ASSERT_TRUE(flow_.queueStart());
  ASSERT_TRUE(flow_.pause("immediate"));
  end(TakeStatus::Complete);
  EXPECT_EQ(flow_.state(), RigState::Paused);
  auto r = flow_.resume();
  ASSERT_TRUE(r);
  EXPECT_FALSE(r.value().contains("retake"));
  ASSERT_EQ(host_.started.size(), 2u);  // the queue went on with b
  EXPECT_EQ(host_.started[1].expression, "b");
}

TEST_F(CaptureFlowTest, ResumeWhileTheInterruptedTakeIsSavedRetakesOnceItEnds) {
  ASSERT_TRUE(flow_.queueAdd({item("a")}, std::nullopt));
  ASSERT_TRUE(flow_.queueStart());
  ASSERT_TRUE(flow_.pause("immediate"));
  auto r = flow_.resume();
  ASSERT_TRUE(r);
  EXPECT_EQ(r.value().at("resuming"), true);
  EXPECT_EQ(host_.started.size(), 1u);
  end(TakeStatus::Interrupted);
  ASSERT_EQ(host_.started.size(), 2u);
  EXPECT_EQ(host_.started[1].expression, "a");
  EXPECT_EQ(flow_.state(), RigState::Capturing);
}

TEST_F(CaptureFlowTest, DeferredPauseWaitsForTheTakeAndResumeBeforeItCancels) {
  ASSERT_TRUE(flow_.queueAdd({item("a"), item("b"), item("c")}, std::nullopt));
  ASSERT_TRUE(flow_.queueStart());
  ASSERT_TRUE(flow_.pause("deferred"));
  EXPECT_TRUE(host_.stops.empty());
  EXPECT_EQ(flow_.state(), RigState::Capturing);
  auto cancelled = flow_.resume();  // before it took effect
  ASSERT_TRUE(cancelled);
  EXPECT_FALSE(cancelled.value().contains("resuming"));
  end(TakeStatus::Complete);
  ASSERT_EQ(host_.started.size(), 2u);  // b runs: the pause was cancelled
  ASSERT_TRUE(flow_.pause("deferred"));
  end(TakeStatus::Complete);
  EXPECT_EQ(flow_.state(), RigState::Paused);
  EXPECT_EQ(host_.started.size(), 2u);
  ASSERT_TRUE(flow_.resume());
  ASSERT_EQ(host_.started.size(), 3u);
  EXPECT_EQ(host_.started[2].expression, "c");
}

TEST_F(CaptureFlowTest, FailedItemGoesBackToTheFrontWholeAndStopsTheQueue) {
  ASSERT_TRUE(flow_.queueAdd({item("a", false), item("b")}, std::nullopt));
  ASSERT_TRUE(flow_.queueStart());
  end(TakeStatus::Failed);
  EXPECT_EQ(host_.started.size(), 1u);
  EXPECT_EQ(flow_.state(), RigState::Idle);
  const json list = flow_.queueList().value();
  ASSERT_EQ(list.at("items").size(), 2u);
  EXPECT_EQ(list.at("items")[0].at("item_id"), "q1");
  EXPECT_EQ(list.at("running"), false);
  EXPECT_EQ(host_.queueReasons().back(), "take_failed");
  ASSERT_TRUE(flow_.queueStart());  // retries it
  EXPECT_EQ(host_.started.back().item_id, "q1");
}

TEST_F(CaptureFlowTest, StartFailureStopsTheQueueAndKeepsTheItem) {
  ASSERT_TRUE(flow_.queueAdd({item("a")}, std::nullopt));
  host_.refuse_start = deviceError("polarizer", "disconnected", "Polarizer polarizer is disconnected.");
  ASSERT_TRUE(flow_.queueStart());
  EXPECT_EQ(flow_.queueList().value().at("items").size(), 1u);
  EXPECT_EQ(host_.queueReasons().back(), "start_failed");
  EXPECT_EQ(host_.events.back().second.at("error").at("device"), "polarizer");
  EXPECT_EQ(flow_.queueList().value().at("running"), false);
}

TEST_F(CaptureFlowTest, AbortDiscardsTheHoldStopsTheQueueAndDarkensWhenNothingRuns) {
  ASSERT_TRUE(flow_.queueAdd({item("a", true), item("b")}, std::nullopt));
  ASSERT_TRUE(flow_.queueStart());
  auto r = flow_.abort();
  ASSERT_TRUE(r);
  EXPECT_TRUE(r.value().at("aborted").is_null());
  EXPECT_EQ(host_.darkened, 1);
  EXPECT_EQ(flow_.state(), RigState::Idle);
  EXPECT_EQ(flow_.queueList().value().at("items").size(), 1u);  // the hold item is gone, b stays
  EXPECT_EQ(flow_.abort().error().reason, "not_running");

  ASSERT_TRUE(flow_.queueStart());  // b
  auto during = flow_.abort();
  EXPECT_EQ(during.value().at("aborted"), "t1");
  EXPECT_EQ(host_.stops, (std::vector<StopRequest>{StopRequest::Abort}));
  EXPECT_EQ(host_.darkened, 1);  // the sequencer darkens a running take
  end(TakeStatus::Aborted);
  EXPECT_EQ(flow_.state(), RigState::Idle);
}

TEST_F(CaptureFlowTest, QueueStopDuringATakeStopsAfterIt) {
  ASSERT_TRUE(flow_.queueAdd({item("a"), item("b")}, std::nullopt));
  ASSERT_TRUE(flow_.queueStart());
  auto r = flow_.queueStop();
  ASSERT_TRUE(r);
  EXPECT_EQ(r.value().at("stopping"), true);
  EXPECT_EQ(r.value().at("running"), true);
  end(TakeStatus::Complete);
  EXPECT_EQ(host_.started.size(), 1u);
  EXPECT_EQ(host_.queueReasons().back(), "stopped");
  EXPECT_EQ(flow_.queueStop().error().reason, "not_running");
}

TEST_F(CaptureFlowTest, IdleIsFaultWhileADeviceIsNotOk) {
  host_.devices_ok = false;
  flow_.devicesChanged();
  EXPECT_EQ(flow_.state(), RigState::Fault);
  EXPECT_FALSE(flow_.refuseStart(false));  // fault does not block: the start recovers devices
  host_.devices_ok = true;
  flow_.devicesChanged();
  EXPECT_EQ(flow_.state(), RigState::Idle);
  EXPECT_EQ(flow_.refuseStart(true)->reason, "busy");  // the sequencer still ends a take
  host_.session = false;
  EXPECT_EQ(flow_.refuseStart(false)->reason, "no_session");
}

TEST_F(CaptureFlowTest, ShutdownStopsTheQueueAndNothingResumes) {
  ASSERT_TRUE(flow_.queueAdd({item("a"), item("b")}, std::nullopt));
  ASSERT_TRUE(flow_.queueStart());
  ASSERT_TRUE(flow_.pause("immediate"));
  flow_.shutdown();
  end(TakeStatus::Interrupted);
  EXPECT_EQ(flow_.state(), RigState::Idle);  // not paused: the daemon is stopping
  EXPECT_EQ(host_.started.size(), 1u);
  EXPECT_EQ(flow_.refuseStart(false)->reason, "busy");
}

}  // namespace
}  // namespace polarig::daemon
