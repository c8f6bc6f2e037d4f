#include "polarig/sequencer/sequencer.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <map>
#include <set>
#include <thread>

#include "stub_rig.h"

namespace polarig::sequencer {
namespace {

using test::CameraScript;
using test::RecordingObserver;
using test::StubTimings;
using test::StubWorld;
using json = nlohmann::json;

class SequencerTest : public ::testing::Test {
 protected:
  explicit SequencerTest(Clock& clock = SteadyClock::instance()) : clock_(clock), world_(clock) {}

  // The sequencer goes first: a derived fixture's clock dies before our members.
  void TearDown() override { seq_.reset(); }

  void build(StubTimings t = {}, SequencerOptions o = {}) {
    rig_ = test::buildStubRig(world_, t);
    ASSERT_TRUE(rig_);
    seq_ = std::make_unique<Sequencer>(*rig_, clock_, o);
    ASSERT_TRUE(seq_->start());
    obs_.sequencer = seq_.get();
  }

  Status startTake(bool keep_order = false) {
    TakeRequest r;
    r.take_id = "001-test";
    r.protocol = test::polarizedGradient15();
    r.keep_order = keep_order;
    return seq_->startTake(std::move(r), &obs_);
  }

  TakeOutcome runTake() {
    EXPECT_TRUE(startTake());
    EXPECT_TRUE(obs_.waitEnded());
    EXPECT_TRUE(seq_->waitIdle(clock_.now() + kSecond));
    return obs_.outcome().value_or(TakeOutcome{});
  }

  bool lightIsDark() const {
    const std::optional<Pattern> p = world_.lightNow();
    return p && *p == Pattern::dark();
  }

  Clock& clock_;
  StubWorld world_;
  std::unique_ptr<drivers::Rig> rig_;
  RecordingObserver obs_;
  std::unique_ptr<Sequencer> seq_;
};

TEST_F(SequencerTest, FullTakeCompletesWithEveryShotInPlanOrder) {
  build();
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  EXPECT_FALSE(out.error);
  EXPECT_TRUE(obs_.busyAtEnd());  // onTakeEnded comes last, then busy() goes false
  EXPECT_FALSE(seq_->busy());

  const auto shots = obs_.captured();
  ASSERT_EQ(shots.size(), 15u);
  EXPECT_TRUE(obs_.failed().empty());
  EXPECT_EQ(world_.triggers().size(), 15u);
  for (std::size_t k = 0; k < shots.size(); ++k) {
    EXPECT_EQ(shots[k].index, static_cast<int>(k));
    EXPECT_EQ(shots[k].attempt, 0);
    EXPECT_EQ(shots[k].cameras, (std::vector<std::string>{"cam0", "cam1"}));
    EXPECT_EQ(shots[k].skew_ns, 0);
    EXPECT_EQ(shots[k].timestamps[0], shots[k].trigger_ns);
    EXPECT_GE(shots[k].trigger_ns, shots[k].deadline_ns);
    EXPECT_EQ(shots[k].planned_offset_ns, out.plan.shots[k].trigger_offset_ns);
    EXPECT_EQ(shots[k].take_start_ns, out.started_ns);
    if (k > 0) {  // the cameras were ready again: exposure + slowest readout
      EXPECT_GE(shots[k].trigger_ns - shots[k - 1].trigger_ns, 3 * kMillisecond);
    }
  }
  // One switch, to parallel; the polarizer stays there.
  EXPECT_EQ(world_.moves(), (std::vector<Polarization>{Polarization::Parallel}));
  EXPECT_EQ(rig_->polarizer().commanded(), Polarization::Parallel);
  EXPECT_TRUE(lightIsDark());
  EXPECT_EQ(world_.prepared(), 2);
  // Stub frames arrive at the trigger, so the take ends at its last trigger.
  EXPECT_GE(out.ended_ns - out.started_ns, out.plan.shots.back().trigger_offset_ns);

  const SequencerCounters c = seq_->counters();
  EXPECT_EQ(c.trigger_error_us.size(), 15u);
  EXPECT_EQ(c.frames_dropped, 0u);
  EXPECT_EQ(c.frames_unexpected, 0u);
  EXPECT_EQ(c.shots_retaken, 0u);
}

TEST_F(SequencerTest, NextTakeStartsWhereThePolarizerIs) {
  build();
  ASSERT_EQ(runTake().status, TakeStatus::Complete);
  RecordingObserver second;
  TakeRequest r;
  r.take_id = "002-test";
  r.protocol = test::polarizedGradient15();
  ASSERT_TRUE(seq_->startTake(std::move(r), &second));
  ASSERT_TRUE(second.waitEnded());
  const TakeOutcome out = *second.outcome();
  EXPECT_EQ(out.status, TakeStatus::Complete);
  EXPECT_EQ(out.plan.start_state, Polarization::Parallel);
  EXPECT_EQ(second.captured().front().index, 8);
  EXPECT_EQ(world_.moves().size(), 2u);  // one switch per take
}

// sequencer.light_table: the table is uploaded in plan order, so a take that
// starts in parallel (after one that ended there) still needs no re-arming,
// and every stored shot read back the entry it was planned at.
TEST_F(SequencerTest, LightTableFollowsThePlanAndReadsBackEveryEntry) {
  world_.makeLightSequencing();
  SequencerOptions o;
  o.light_table = true;
  build({}, o);
  ASSERT_EQ(runTake().status, TakeStatus::Complete);
  RecordingObserver second;
  TakeRequest r;
  r.take_id = "002-test";
  r.protocol = test::polarizedGradient15();
  ASSERT_TRUE(seq_->startTake(std::move(r), &second));
  ASSERT_TRUE(second.waitEnded());
  const TakeOutcome out = *second.outcome();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  ASSERT_EQ(out.plan.start_state, Polarization::Parallel);
  const auto captured = second.captured();  // a copy: keep it alive
  ASSERT_EQ(captured.size(), 15u);
  for (std::size_t k = 0; k < captured.size(); ++k) {
    const auto& c = captured[k];
    EXPECT_EQ(c.readback.value("light_entry", json(-1)), json(k)) << "shot " << c.index << ": " << c.readback.dump();
    EXPECT_EQ(c.index, out.plan.shots[k].index);
  }
  EXPECT_EQ(world_.tableSelects(), 0);
  EXPECT_EQ(world_.liveEntries().size(), 30u);
}

// A controller that misses an advance shows the wrong entry: that shot fails
// (light_mismatch) as soon as its pulse is read back, and is re-shot next.
// The controller then shows the entry the re-shoot needs (it advanced after
// the failed pulse), which the read-back confirms, so nothing is re-armed.
TEST_F(SequencerTest, LightTableMismatchFailsTheShotAndReShootsIt) {
  world_.makeLightSequencing();
  SequencerOptions o;
  o.light_table = true;
  build({}, o);
  ASSERT_TRUE(startTake());
  world_.skipLightAdvances(1);  // the first pulse does not advance
  ASSERT_TRUE(obs_.waitEnded());
  const TakeOutcome out = *obs_.outcome();
  EXPECT_EQ(out.status, TakeStatus::Complete);
  EXPECT_EQ(out.shots_retaken, 1);
  ASSERT_FALSE(obs_.failed().empty());
  EXPECT_EQ(obs_.failed().front().error.reason, "light_mismatch");
  EXPECT_EQ(world_.triggers().size(), 16u);  // one pulse more than the shots
  const auto captured = obs_.captured();
  ASSERT_EQ(captured.size(), 15u);
  for (const auto& c : captured) {
    const int want = c.index;  // plan order = protocol order from crossed
    EXPECT_EQ(c.readback.value("light_entry", json(-1)), json(want)) << c.readback.dump();
  }
  EXPECT_EQ(rig_->light().state(), drivers::DeviceState::Ok);
}

TEST_F(SequencerTest, LightTableNeedsALightThatCanSequence) {
  SequencerOptions o;
  o.light_table = true;
  build({}, o);
  const TakeOutcome out = runTake();
  EXPECT_EQ(out.status, TakeStatus::Failed);
  ASSERT_TRUE(out.error);
  EXPECT_EQ(out.error->reason, "unsupported");
  EXPECT_NE(out.error->message.find("light0"), std::string::npos) << out.error->message;
  EXPECT_EQ(rig_->light().state(), drivers::DeviceState::Ok);  // a wrong request, not a fault
}

TEST_F(SequencerTest, BusyWhileATakeRuns) {
  build();
  ASSERT_TRUE(startTake());
  const Status again = startTake();
  ASSERT_FALSE(again);
  EXPECT_EQ(again.error().code, ErrorCode::NotAllowed);
  EXPECT_EQ(again.error().reason, "busy");
  ASSERT_TRUE(obs_.waitEnded());
  EXPECT_EQ(obs_.outcome()->status, TakeStatus::Complete);
}

TEST_F(SequencerTest, DroppedFrameReshootsThatShotOnly) {
  build();
  CameraScript s;
  s.drop = 1;
  s.drop_after = 3;  // the fourth trigger: protocol shot 3
  world_.scriptCamera("cam1", s);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  EXPECT_EQ(out.shots_retaken, 1);
  EXPECT_EQ(seq_->counters().shots_retaken, 1u);
  EXPECT_EQ(seq_->counters().frames_dropped, 1u);

  const auto failed = obs_.failed();
  ASSERT_EQ(failed.size(), 1u);
  EXPECT_EQ(failed[0].index, 3);
  EXPECT_EQ(failed[0].attempt, 0);
  EXPECT_EQ(failed[0].error.device, "cam1");
  EXPECT_EQ(failed[0].error.reason, "frame_dropped");

  const auto shots = obs_.captured();
  ASSERT_EQ(shots.size(), 15u);
  std::map<int, int> attempts;
  for (const auto& c : shots) {
    EXPECT_EQ(attempts.count(c.index), 0u) << "shot " << c.index << " delivered twice";
    attempts[c.index] = c.attempt;
  }
  EXPECT_EQ(attempts.size(), 15u);
  for (const auto& [index, attempt] : attempts) EXPECT_EQ(attempt, index == 3 ? 1 : 0);
  EXPECT_EQ(world_.triggers().size(), 16u);
  EXPECT_TRUE(lightIsDark());
}

TEST_F(SequencerTest, DroppedFrameRestartsTheTakeInTakeScope) {
  SequencerOptions o;
  o.retry_scope = RetryScope::Take;
  build({}, o);
  CameraScript s;
  s.drop = 1;
  s.drop_after = 3;
  world_.scriptCamera("cam1", s);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  EXPECT_EQ(out.shots_retaken, 1);
  ASSERT_EQ(obs_.failed().size(), 1u);
  EXPECT_EQ(obs_.failed()[0].error.reason, "frame_dropped");

  // Shots 0-2 came first, then the whole set again as attempt 1 (shot 4,
  // already fired when shot 3 failed, is discarded).
  const auto shots = obs_.captured();
  ASSERT_EQ(shots.size(), 18u);
  std::set<int> second;
  for (std::size_t k = 0; k < shots.size(); ++k) {
    EXPECT_EQ(shots[k].attempt, k < 3 ? 0 : 1);
    if (k >= 3) second.insert(shots[k].index);
  }
  EXPECT_EQ(second.size(), 15u);
  EXPECT_EQ(world_.triggers().size(), 20u);
}

TEST_F(SequencerTest, ExceedingMaxRetriesFailsNamingTheCamera) {
  SequencerOptions o;
  o.max_retries = 2;
  build({}, o);
  CameraScript s;
  s.drop = 1000;
  s.drop_after = 0;
  world_.scriptCamera("cam1", s);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Failed);
  ASSERT_TRUE(out.error);
  EXPECT_EQ(out.error->code, ErrorCode::DeviceFault);
  EXPECT_EQ(out.error->device, "cam1");
  EXPECT_EQ(out.error->reason, "frame_dropped");
  EXPECT_EQ(out.shots_retaken, 2);
  int dropped = 0;  // plus the shot in flight at the end, reported "cancelled"
  for (const auto& f : obs_.failed()) dropped += f.error.reason == "frame_dropped" ? 1 : 0;
  EXPECT_EQ(dropped, 3);
  EXPECT_TRUE(obs_.captured().empty());
  EXPECT_TRUE(lightIsDark());
}

TEST_F(SequencerTest, CorruptAndLateFramesAreReshot) {
  build();
  CameraScript corrupt;
  corrupt.corrupt = 1;
  world_.scriptCamera("cam0", corrupt);
  CameraScript late;
  late.late = 1;
  late.late_ns = 2500 * kMicrosecond;  // past the window (1 ms exposure + 1 ms tolerance)
  world_.scriptCamera("cam1", late);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  const auto failed = obs_.failed();
  ASSERT_EQ(failed.size(), 1u);  // both on shot 0: the first failure names it
  EXPECT_EQ(failed[0].index, 0);
  EXPECT_EQ(failed[0].error.device, "cam0");
  EXPECT_EQ(failed[0].error.reason, "frame_corrupt");
  EXPECT_EQ(seq_->counters().frames_dropped, 2u);
  EXPECT_EQ(obs_.captured().size(), 15u);
}

TEST_F(SequencerTest, LateFrameNamesTheCamera) {
  build();
  CameraScript late;
  late.late = 1;
  late.late_ns = 2500 * kMicrosecond;
  world_.scriptCamera("cam1", late);
  ASSERT_EQ(runTake().status, TakeStatus::Complete);
  ASSERT_EQ(obs_.failed().size(), 1u);
  EXPECT_EQ(obs_.failed()[0].error.device, "cam1");
  EXPECT_EQ(obs_.failed()[0].error.reason, "frame_late");
}

TEST_F(SequencerTest, UnexpectedFramesAreCountedAndIgnored) {
  build();
  CameraScript extra;
  extra.extra = 1;
  world_.scriptCamera("cam0", extra);
  ASSERT_EQ(runTake().status, TakeStatus::Complete);
  EXPECT_EQ(seq_->counters().frames_unexpected, 1u);
  EXPECT_TRUE(obs_.failed().empty());
}

TEST_F(SequencerTest, FullInboxDropsAndCounts) {
  SequencerOptions o;
  o.frame_inbox = 1;  // two cameras: the second frame of every shot is dropped
  o.max_retries = 0;
  build({}, o);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Failed);
  EXPECT_EQ(out.error->reason, "frame_dropped");
  EXPECT_GE(seq_->counters().frames_dropped, 1u);
}

TEST_F(SequencerTest, LightCommandErrorIsRetriedAfterRecovery) {
  build();
  world_.failLight(1);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  ASSERT_EQ(obs_.failed().size(), 1u);
  EXPECT_EQ(obs_.failed()[0].error.device, "light0");
  EXPECT_EQ(obs_.failed()[0].error.reason, "timeout");
  EXPECT_EQ(out.shots_retaken, 1);
  EXPECT_EQ(rig_->light().state(), drivers::DeviceState::Ok);
}

TEST_F(SequencerTest, TriggerErrorIsRetried) {
  build();
  world_.failTrigger(1);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  ASSERT_EQ(obs_.failed().size(), 1u);
  EXPECT_EQ(obs_.failed()[0].error.device, "trig0");
  EXPECT_EQ(obs_.captured().size(), 15u);
}

TEST_F(SequencerTest, StuckPolarizerFailsNotInPositionNamingIt) {
  SequencerOptions o;
  o.max_retries = 1;
  build({}, o);
  world_.setPolarizerStuck(true);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Failed);
  ASSERT_TRUE(out.error);
  EXPECT_EQ(out.error->device, "pol0");
  EXPECT_EQ(out.error->reason, "not_in_position");
  EXPECT_EQ(out.error->code, ErrorCode::DeviceFault);
  // The cross shots before the switch were all kept.
  const auto shots = obs_.captured();
  ASSERT_EQ(shots.size(), 8u);
  for (std::size_t k = 0; k < shots.size(); ++k) EXPECT_EQ(shots[k].index, static_cast<int>(k));
  EXPECT_EQ(world_.moves().size(), 2u);  // the retry commands the move again
  EXPECT_TRUE(lightIsDark());
}

TEST_F(SequencerTest, DisconnectedDeviceFailsAtOnceWithoutRetry) {
  build();
  world_.disconnectLightAt(3);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Failed);
  ASSERT_TRUE(out.error);
  EXPECT_EQ(out.error->device, "light0");
  EXPECT_EQ(out.error->reason, "disconnected");
  EXPECT_EQ(out.shots_retaken, 0);
  EXPECT_EQ(obs_.failed().size(), 1u);
  EXPECT_EQ(obs_.captured().size(), 3u);
  EXPECT_EQ(world_.triggers().size(), 3u);
}

TEST_F(SequencerTest, DisconnectedBeforeTheTakeFailsBeforeAnyTrigger) {
  build();
  world_.disconnectLightAt(0);
  EXPECT_FALSE(rig_->light().setPattern(Pattern::full()));
  ASSERT_EQ(rig_->light().state(), drivers::DeviceState::Disconnected);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Failed);
  EXPECT_EQ(out.error->device, "light0");
  EXPECT_EQ(out.error->reason, "disconnected");
  EXPECT_TRUE(world_.triggers().empty());
  EXPECT_TRUE(obs_.captured().empty());
}

TEST_F(SequencerTest, AbortEndsAbortedKeepingCompleteShots) {
  build();
  std::size_t fired_at_stop = 0;
  obs_.on_captured = [&](const RecordingObserver::Captured&, std::size_t n) {
    if (n == 3) {
      fired_at_stop = world_.triggers().size();
      seq_->requestStop(StopRequest::Abort);
    }
  };
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Aborted);
  // The stub cameras deliver at the pulse: every shot fired had its frames
  // in hand, so every one is kept, and nothing fires after the abort.
  EXPECT_EQ(world_.triggers().size(), fired_at_stop);
  EXPECT_EQ(obs_.captured().size(), world_.triggers().size());
  EXPECT_GE(obs_.captured().size(), 3u);
  EXPECT_TRUE(lightIsDark());
}

// With the default bound every shot fired before the stop is finished and
// kept, in order, and nothing fires after it.
TEST_F(SequencerTest, AfterShotFinishesEveryShotInFlightAndEndsInterrupted) {
  std::size_t fired_at_stop = 0;
  build();
  obs_.on_captured = [&](const RecordingObserver::Captured&, std::size_t n) {
    if (n == 3) {
      fired_at_stop = world_.triggers().size();
      seq_->requestStop(StopRequest::AfterShot);
    }
  };
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Interrupted);
  const auto shots = obs_.captured();
  ASSERT_GE(shots.size(), 3u);
  EXPECT_EQ(shots.size(), world_.triggers().size());
  EXPECT_LE(world_.triggers().size(), fired_at_stop + 1);  // at most the one being fired
  EXPECT_LE(shots.size(), 3u + SequencerOptions{}.shots_in_flight + 1);
  for (std::size_t k = 0; k < shots.size(); ++k) EXPECT_EQ(shots[k].index, static_cast<int>(k));
  EXPECT_TRUE(obs_.failed().empty());
  EXPECT_TRUE(lightIsDark());
}

// Frames that reach the host late (here 40 ms after their trigger, over two shot
// spacings) hold back no trigger while they fit in the in-flight bound; with
// one shot in flight the same delay stretches the take. Returns the last
// trigger's offset over the plan's.
class LateDeliveryTest : public SequencerTest {
 protected:
  double lastTriggerOverPlan(std::size_t in_flight) {
    StubTimings t;
    t.exposure_ns = 5 * kMillisecond;
    t.readout_ns = 10 * kMillisecond;
    t.settle_ns = 1 * kMillisecond;
    t.switch_ns = 20 * kMillisecond;
    t.polarizer_timeout_ns = 100 * kMillisecond;
    t.camera_timeout_ns = 500 * kMillisecond;
    SequencerOptions o;
    o.shots_in_flight = in_flight;
    build(t, o);
    CameraScript slow;
    slow.delivery_delay_ns = 40 * kMillisecond;
    world_.scriptCamera("cam0", slow);
    world_.scriptCamera("cam1", slow);
    const TakeOutcome out = runTake();
    EXPECT_EQ(out.status, TakeStatus::Complete);
    const auto shots = obs_.captured();
    EXPECT_EQ(shots.size(), 15u);
    TimeNs last = 0;
    for (const auto& c : shots) last = std::max(last, c.trigger_ns - out.started_ns);
    const double r = static_cast<double>(last) / static_cast<double>(out.plan.shots.back().trigger_offset_ns);
    std::printf("last trigger / planned with %zu in flight: %.3f\n", in_flight, r);
    return r;
  }
};

TEST_F(LateDeliveryTest, DoesNotHoldTheNextTriggerWithinTheBound) {
  EXPECT_LT(lastTriggerOverPlan(3), 1.15);
}

// The counter-case, so the test above cannot pass by the delay not happening.
TEST_F(LateDeliveryTest, StretchesTheTakeWithOneShotInFlight) {
  EXPECT_GT(lastTriggerOverPlan(1), 1.2);
}

TEST_F(SequencerTest, AbortWakesALongPolarizerWait) {
  StubTimings t;
  t.polarizer_timeout_ns = 5 * kSecond;
  build(t);
  world_.setPolarizerStuck(true);
  ASSERT_TRUE(startTake());
  const auto begin = std::chrono::steady_clock::now();
  // Shot 7 is handed over only after the next trigger, which never comes.
  while (obs_.captured().size() < 7 &&
         std::chrono::steady_clock::now() - begin < std::chrono::seconds(2)) {
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(20));  // now in the polarizer wait
  const auto stop = std::chrono::steady_clock::now();
  seq_->requestStop(StopRequest::Abort);
  ASSERT_TRUE(obs_.waitEnded(2000));
  EXPECT_LT(std::chrono::steady_clock::now() - stop, std::chrono::milliseconds(500));
  EXPECT_EQ(obs_.outcome()->status, TakeStatus::Aborted);
  EXPECT_EQ(obs_.captured().size(), 8u);  // shot 7's frames were already in hand
  EXPECT_TRUE(lightIsDark());
}

// The benchmark's latencies (5 ms exposure, 10 ms readout, 1 ms settle,
// 20 ms switch): trigger deadlines are met well within a millisecond. The
// benchmark proper (p99 over many takes) lives in bench/.
TEST_F(SequencerTest, TriggerDeadlinesAreMetAtBenchmarkLatencies) {
  StubTimings t;
  t.exposure_ns = 5 * kMillisecond;
  t.readout_ns = 10 * kMillisecond;
  t.settle_ns = 1 * kMillisecond;
  t.switch_ns = 20 * kMillisecond;
  t.polarizer_timeout_ns = 100 * kMillisecond;
  build(t);
  const TakeOutcome out = runTake();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  EXPECT_EQ(out.plan.duration_ns, 236 * kMillisecond);
  std::vector<double> errors = seq_->counters().trigger_error_us;
  ASSERT_EQ(errors.size(), 15u);
  std::sort(errors.begin(), errors.end());
  EXPECT_GE(errors.front(), 0.0);
  EXPECT_LT(errors[7], 200.0);   // median
  EXPECT_LT(errors[13], 1000.0); // one outlier tolerated: this VM is shared
  const auto shots = obs_.captured();
  const double actual = static_cast<double>(shots.back().trigger_ns - out.started_ns);
  EXPECT_LE(actual / static_cast<double>(out.plan.shots.back().trigger_offset_ns), 1.05);
  RecordProperty("max_trigger_error_us", std::to_string(errors.back()));
  std::printf("trigger error us: median %.1f max %.1f; last trigger %.2f ms (planned %.2f)\n",
              errors[7], errors.back(), actual / 1e6,
              nsToMs(out.plan.shots.back().trigger_offset_ns));
}

TEST_F(SequencerTest, ShutdownInterruptsTheTake) {
  StubTimings t;
  t.polarizer_timeout_ns = 5 * kSecond;
  build(t);
  world_.setPolarizerStuck(true);
  ASSERT_TRUE(startTake());
  std::this_thread::sleep_for(std::chrono::milliseconds(60));
  seq_->shutdown();  // joins the take thread
  ASSERT_TRUE(obs_.outcome());
  EXPECT_EQ(obs_.outcome()->status, TakeStatus::Interrupted);
  EXPECT_FALSE(seq_->busy());
  EXPECT_TRUE(lightIsDark());
  const Status refused = startTake();
  ASSERT_FALSE(refused);
  EXPECT_EQ(refused.error().reason, "not_started");
}

// On a ManualClock nothing happens until the test moves time: every deadline
// comes from the injected clock.
class ManualClockSequencerTest : public SequencerTest {
 protected:
  ManualClockSequencerTest() : SequencerTest(manual_) {}
  static constexpr TimeNs kStart = 1000 * kSecond;
  ManualClock manual_{kStart};
};

TEST_F(ManualClockSequencerTest, DeadlinesComeFromTheClock) {
  StubTimings t;  // whole milliseconds, so every deadline lies on the 1 ms grid
  t.settle_ns = 1 * kMillisecond;
  t.switch_ns = 2 * kMillisecond;
  SequencerOptions o;
  o.poll_interval_ns = 1 * kMillisecond;
  build(t, o);
  ASSERT_TRUE(startTake());

  // Time stands still: the first trigger (1 ms after the start) never comes.
  std::this_thread::sleep_for(std::chrono::milliseconds(50));
  EXPECT_TRUE(world_.triggers().empty());
  EXPECT_TRUE(seq_->busy());
  EXPECT_EQ(manual_.waiters(), 1);

  const auto guard = std::chrono::steady_clock::now() + std::chrono::seconds(10);
  int steps = 0;
  while (!obs_.outcome() && std::chrono::steady_clock::now() < guard) {
    if (manual_.waiters() > 0) {
      manual_.advance(1 * kMillisecond);
      ++steps;
      std::this_thread::sleep_for(std::chrono::microseconds(300));
    } else {
      std::this_thread::yield();
    }
  }
  ASSERT_TRUE(obs_.waitEnded(1000));
  const TakeOutcome out = *obs_.outcome();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  EXPECT_EQ(out.started_ns, kStart);
  const auto shots = obs_.captured();
  ASSERT_EQ(shots.size(), 15u);
  // The first deadline is exactly the plan's, in manual time.
  EXPECT_EQ(shots[0].deadline_ns, kStart + out.plan.shots[0].trigger_offset_ns);
  for (const auto& s : shots) {
    EXPECT_GE(s.trigger_ns, s.deadline_ns);
    EXPECT_EQ((s.trigger_ns - kStart) % kMillisecond, 0);  // fired when the test moved time
    EXPECT_EQ(s.timestamps[0], s.trigger_ns);
  }
  // The take took at least its plan in manual time (stub frames arrive at
  // the trigger, so it ends at the last one), and the test stepped all of it.
  const TimeNs last = out.plan.shots.back().trigger_offset_ns;
  EXPECT_GE(out.ended_ns - out.started_ns, last);
  EXPECT_GE(steps * kMillisecond, last);
  EXPECT_TRUE(lightIsDark());
}

// Steps manual time 1 ms at a time while the sequencer waits, once jumping
// `stall` instead (a daemon stopped or starved) when `after` triggers have fired.
void stepWithStall(ManualClock& clock, test::StubWorld& world, test::RecordingObserver& obs, std::size_t after,
                   TimeNs stall) {
  const auto guard = std::chrono::steady_clock::now() + std::chrono::seconds(10);
  bool stalled = false;
  while (!obs.outcome() && std::chrono::steady_clock::now() < guard) {
    if (clock.waiters() == 0) {
      std::this_thread::yield();
      continue;
    }
    if (!stalled && world.triggers().size() == after) {
      clock.advance(stall);
      stalled = true;
    } else {
      clock.advance(1 * kMillisecond);
    }
    std::this_thread::sleep_for(std::chrono::microseconds(300));
  }
}

TEST_F(ManualClockSequencerTest, ShotsRecordWhereThePlanPutThem) {
  build();
  ASSERT_TRUE(startTake());
  stepWithStall(manual_, world_, obs_, 100, 0);  // no stall
  ASSERT_TRUE(obs_.waitEnded(1000));
  const TakeOutcome out = *obs_.outcome();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  std::map<int, TimeNs> planned;
  for (const PlannedShot& p : out.plan.shots) planned[p.index] = p.trigger_offset_ns;
  for (const auto& s : obs_.captured()) {
    EXPECT_EQ(s.planned_trigger_ns, out.started_ns + planned.at(s.index));
    EXPECT_GE(s.trigger_ns, s.planned_trigger_ns);  // never early
  }
}

TEST_F(ManualClockSequencerTest, ShotLaterThanPlannedBeyondTheBoundFailsScheduleSlip) {
  SequencerOptions o;
  o.poll_interval_ns = 1 * kMillisecond;
  o.max_shot_slip_ns = 100 * kMillisecond;
  o.max_take_spread_factor = 0;  // only the per-shot bound here
  build({}, o);
  ASSERT_TRUE(startTake());
  stepWithStall(manual_, world_, obs_, 5, 150 * kMillisecond);
  ASSERT_TRUE(obs_.waitEnded(1000));
  const TakeOutcome out = *obs_.outcome();
  ASSERT_EQ(out.status, TakeStatus::Failed);
  ASSERT_TRUE(out.error);
  EXPECT_EQ(out.error->reason, "schedule_slip");
  EXPECT_NE(out.error->message.find("later than planned"), std::string::npos) << out.error->message;
  EXPECT_EQ(world_.triggers().size(), 6u);  // nothing fired after the late one
  EXPECT_TRUE(lightIsDark());
}

TEST_F(ManualClockSequencerTest, StallWithinTheBoundsStillCompletes) {
  SequencerOptions o;
  o.poll_interval_ns = 1 * kMillisecond;
  o.max_shot_slip_ns = 100 * kMillisecond;
  o.max_take_spread_factor = 4;
  build({}, o);
  ASSERT_TRUE(startTake());
  stepWithStall(manual_, world_, obs_, 5, 20 * kMillisecond);
  ASSERT_TRUE(obs_.waitEnded(1000));
  const TakeOutcome out = *obs_.outcome();
  ASSERT_EQ(out.status, TakeStatus::Complete);
  const auto shots = obs_.captured();
  ASSERT_EQ(shots.size(), 15u);
  // Every shot after the stall carries it in its slip against the plan,
  // less what the sequencer was waiting for anyway when it came (at most a
  // shot's spacing here: 1 ms exposure + 2 ms readout).
  for (std::size_t k = 5; k < shots.size(); ++k) {
    EXPECT_GE(shots[k].trigger_ns - shots[k].planned_trigger_ns, 17 * kMillisecond) << k;
    EXPECT_LT(shots[k].trigger_ns - shots[k].planned_trigger_ns, 100 * kMillisecond) << k;
  }
  for (std::size_t k = 0; k < 5; ++k)
    EXPECT_LT(shots[k].trigger_ns - shots[k].planned_trigger_ns, 6 * kMillisecond) << k;  // 1 ms time steps
}

TEST_F(ManualClockSequencerTest, TakeSpreadBeyondTheBoundFailsScheduleSlip) {
  SequencerOptions o;
  o.poll_interval_ns = 1 * kMillisecond;
  o.max_shot_slip_ns = 0;  // only the spread bound here
  o.max_take_spread_factor = 4;
  build({}, o);
  ASSERT_TRUE(startTake());
  stepWithStall(manual_, world_, obs_, 5, 3 * kSecond);  // SIGSTOP for 3 s mid-take
  ASSERT_TRUE(obs_.waitEnded(1000));
  const TakeOutcome out = *obs_.outcome();
  ASSERT_EQ(out.status, TakeStatus::Failed);
  ASSERT_TRUE(out.error);
  EXPECT_EQ(out.error->reason, "schedule_slip");
  EXPECT_NE(out.error->message.find("the plan's"), std::string::npos) << out.error->message;
  EXPECT_EQ(world_.triggers().size(), 6u);  // no shot fired after the one that showed it
  EXPECT_EQ(out.shots_retaken, 0);
  EXPECT_TRUE(lightIsDark());
}

TEST_F(ManualClockSequencerTest, BusyUntilTimeMovesThenAbort) {
  build();
  ASSERT_TRUE(startTake());
  std::this_thread::sleep_for(std::chrono::milliseconds(20));
  EXPECT_TRUE(seq_->busy());
  EXPECT_EQ(startTake().error().reason, "busy");
  seq_->requestStop(StopRequest::Abort);
  ASSERT_TRUE(obs_.waitEnded(2000));
  EXPECT_EQ(obs_.outcome()->status, TakeStatus::Aborted);
  EXPECT_TRUE(world_.triggers().empty());
  EXPECT_FALSE(seq_->busy());
}

}  // namespace
}  // namespace polarig::sequencer
