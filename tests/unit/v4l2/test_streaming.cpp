// Streaming against a mocked UVC camera: software capture (which frame a
// pulse gets), pixels and timestamps, pool exhaustion, DQBUF errors, unplug,
// recover, stop.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <algorithm>

#include "v4l2_rig.h"

namespace polarig::drivers::v4l2 {
namespace {

using test::baseParams;
using test::V4l2Rig;
using ::testing::HasSubstr;

constexpr TimeNs kPeriod = 10 * kMillisecond;  // 100 fps
constexpr TimeNs kJitter = 2 * kMillisecond;   // scheduling slack on a shared 2-core VM

std::uint16_t px(const Frame& f, int x, int y) {
  return reinterpret_cast<const std::uint16_t*>(f.pixels.data())[y * f.width + x];
}

// Every pixel is the mock's pattern for the frame's own sequence number.
void expectPattern(const Frame& f, std::uint32_t mask, int shift = 0) {
  for (int y = 0; y < f.height; y += 7)
    for (int x = 0; x < f.width; x += 5)
      ASSERT_EQ(px(f, x, y),
                ((mock::MockUvcIo::patternValue(f.sequence, static_cast<std::uint32_t>(x),
                                                static_cast<std::uint32_t>(y)) &
                  mask)
                 << shift))
          << "pixel " << x << "," << y << " of frame " << f.sequence;
}

TEST(V4l2Streaming, OneFramePerPulseInOrderWithTheRightPixels) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  const auto pulses = r.pulses(6);
  ASSERT_TRUE(r.waitFrames(6));
  auto frames = r.takeFrames();
  ASSERT_EQ(frames.size(), 6u);
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const Frame& f = frames[i];
    EXPECT_EQ(f.camera, "uvc0");
    EXPECT_EQ(f.width, 160);
    EXPECT_EQ(f.height, 120);
    EXPECT_EQ(f.bit_depth, 8);
    EXPECT_EQ(f.status, FrameStatus::Ok);
    // The next-exposure rule: the first exposure starting at or after the pulse.
    EXPECT_GE(f.timestamp_ns, pulses[i]);
    EXPECT_LE(f.timestamp_ns, pulses[i] + kPeriod + kJitter);
    EXPECT_GE(f.delivered_ns, f.timestamp_ns + 2 * kMillisecond);  // after the exposure ends
    if (i > 0) {
      EXPECT_GT(f.sequence, frames[i - 1].sequence);
      EXPECT_GT(f.timestamp_ns, frames[i - 1].timestamp_ns);
    }
    expectPattern(f, 0xFF);
  }
  EXPECT_EQ(r.counter("frames_delivered"), 6u);
  EXPECT_EQ(r.counter("triggers_accepted"), 6u);
  EXPECT_GT(r.counter("frames_unclaimed"), 0u);  // free-running frames nobody asked for
  EXPECT_EQ(r.cam->describe()["info"]["timestamps"], "driver, monotonic, start of exposure");
}

TEST(V4l2Streaming, Y16KeepsItsSignificantBitsAndSkipsRowPadding) {
  mock::MockUvcSpec spec;
  spec.row_padding = 24;
  spec.y16_bits = 12;
  V4l2Rig r(spec);
  nlohmann::json p = baseParams();
  p["pixel_format"] = "Y16 ";
  p["bit_depth"] = 12;
  ASSERT_TRUE(r.buildAndOpen(p).ok());
  EXPECT_EQ(r.cam->describe()["info"]["bytes_per_line"], 160 * 2 + 24);
  ASSERT_TRUE(r.start().ok());
  r.pulses(2);
  ASSERT_TRUE(r.waitFrames(2));
  for (const Frame& f : r.takeFrames()) {
    EXPECT_EQ(f.bit_depth, 12);
    expectPattern(f, 0xFFF);
  }
}

TEST(V4l2Streaming, Y16WithoutBitDepthIsSixteenBits) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p["pixel_format"] = "Y16 ";
  ASSERT_TRUE(r.buildAndOpen(p).ok());
  EXPECT_EQ(r.cam->model().bit_depth, 16);
  ASSERT_TRUE(r.start().ok());
  r.pulses(1);
  ASSERT_TRUE(r.waitFrames(1));
  expectPattern(r.takeFrames()[0], 0xFFF, 4);  // the mock's 12 bits, left-justified
}

TEST(V4l2Streaming, YuyvDeliversLuma) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p["pixel_format"] = "YUYV";
  ASSERT_TRUE(r.buildAndOpen(p).ok());
  ASSERT_TRUE(r.start().ok());
  r.pulses(1);
  ASSERT_TRUE(r.waitFrames(1));
  const Frame f = std::move(r.takeFrames()[0]);
  EXPECT_EQ(f.bit_depth, 8);
  expectPattern(f, 0xFF);
}

TEST(V4l2Streaming, ContainingExposureRule) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p["capture_rule"] = "containing_exposure";
  p["exposure_us"] = 8000;  // 8 of every 10 ms
  ASSERT_TRUE(r.buildAndOpen(p).ok());
  EXPECT_EQ(r.cam->model().trigger_to_exposure_ns, 0);
  ASSERT_TRUE(r.start().ok());
  const auto pulses = r.pulses(5, 23 * kMillisecond);  // walks through the frame phase
  ASSERT_TRUE(r.waitFrames(5));
  auto frames = r.takeFrames();
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const TimeNs e = frames[i].timestamp_ns, t = pulses[i];
    // The exposure ends after the pulse, and began at most a frame before it
    // (a pulse in the 2 ms gap gets the next exposure).
    EXPECT_GT(e + 8 * kMillisecond, t) << i;
    EXPECT_LE(e + 8 * kMillisecond - t, kPeriod + kJitter) << i;
  }
}

TEST(V4l2Streaming, TwoPulsesBeforeOneExposureGiveOneFrame) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  r.bus.publish(SteadyClock::instance().now());
  r.bus.publish(SteadyClock::instance().now() + 1000);
  ASSERT_TRUE(r.waitFrames(1));
  ASSERT_TRUE(r.waitCounter("triggers_ignored", 1));
  std::this_thread::sleep_for(std::chrono::milliseconds(40));
  EXPECT_EQ(r.frameCount(), 1u);
}

TEST(V4l2Streaming, APulsePublishedLateStillGetsTheExposureAfterIt) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p["fps"] = 5;  // 200 ms frames: room to publish "late" between two of them
  ASSERT_TRUE(r.buildAndOpen(p).ok());
  ASSERT_TRUE(r.start().ok());
  ASSERT_TRUE(r.waitCounter("frames_dequeued", 1));
  const std::uint64_t n = r.counter("frames_dequeued");
  while (r.counter("frames_dequeued") == n)
    std::this_thread::sleep_for(std::chrono::microseconds(200));
  // That frame's exposure began 3 ms (plus however long this thread took to
  // notice) before `seen`, the one before it 200 ms earlier. A pulse dated
  // 190 ms ago, as if its publisher had been preempted, belongs to it: the
  // unclaimed frame is held, so it is not lost.
  const TimeNs seen = SteadyClock::instance().now();
  const TimeNs pulse = seen - 190 * kMillisecond;
  r.bus.publish(pulse);
  ASSERT_TRUE(r.waitFrames(1));
  const Frame f = std::move(r.takeFrames()[0]);
  EXPECT_EQ(r.counter("pulses_late"), 1u);
  EXPECT_GE(f.timestamp_ns, pulse);
  EXPECT_LE(f.timestamp_ns, seen);
}

TEST(V4l2Streaming, TimestampsNotOnTheMonotonicClockAreMappedAndSaidSo) {
  mock::MockUvcSpec spec;
  spec.timestamp_flags = V4L2_BUF_FLAG_TIMESTAMP_COPY;
  V4l2Rig r(spec);
  // 30 fps: the mapping (dequeue time - exposure - one frame) moves with the
  // acquisition thread's scheduling delay; 33 ms frames leave room for it.
  nlohmann::json p = baseParams();
  p["fps"] = 30;
  constexpr TimeNs kPeriod30 = 33'333'333;
  ASSERT_TRUE(r.buildAndOpen(p).ok());
  ASSERT_TRUE(r.start().ok());
  const auto pulses = r.pulses(4, 80 * kMillisecond);
  // A stall of the acquisition thread longer than half a frame moves the
  // mapped time past the rule's reach: that pulse is then missed, and
  // counted. Every pulse must be accounted for; most must get a frame.
  auto accounted = [&] { return r.frameCount() + r.counter("pulses_missed") >= 4; };
  for (int i = 0; i < 1000 && !accounted(); ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  ASSERT_TRUE(accounted()) << r.cam->describe()["counters"].dump();
  auto frames = r.takeFrames();
  ASSERT_GE(frames.size(), 3u) << r.cam->describe()["counters"].dump();
  for (const Frame& f : frames) {
    // Mapped from the dequeue time: just after some pulse, not the driver's wall clock.
    const auto it = std::upper_bound(pulses.begin(), pulses.end(), f.timestamp_ns);
    ASSERT_NE(it, pulses.begin()) << "frame before every pulse";
    EXPECT_LE(f.timestamp_ns, *(it - 1) + kPeriod30 + kPeriod30 / 2);
  }
  EXPECT_GE(r.counter("frames_timestamp_mapped"), 3u);
  EXPECT_THAT(r.cam->describe()["info"]["timestamps"].get<std::string>(), HasSubstr("mapped"));
}

TEST(V4l2Streaming, EndOfFrameTimestampsAreTakenBackToTheExposureStart) {
  mock::MockUvcSpec spec;
  spec.timestamp_flags = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | V4L2_BUF_FLAG_TSTAMP_SRC_EOF;
  V4l2Rig r(spec);
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  const auto pulses = r.pulses(3);
  ASSERT_TRUE(r.waitFrames(3));
  auto frames = r.takeFrames();
  // The mock's frame is done 1 ms after its exposure ends; the estimate takes
  // a whole frame interval for that, so it lands up to 9 ms early.
  for (std::size_t i = 0; i < frames.size(); ++i) {
    EXPECT_GE(frames[i].timestamp_ns, pulses[i] - 9 * kMillisecond - kJitter);
    EXPECT_LE(frames[i].timestamp_ns, pulses[i] + kPeriod + kJitter);
  }
  EXPECT_THAT(r.cam->describe()["info"]["timestamps"].get<std::string>(),
              HasSubstr("end of frame"));
}

TEST(V4l2Streaming, PoolExhaustionDropsAndCountsWithoutBlocking) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen(baseParams(), test::calibration(), /*pool_frames=*/2).ok());
  ASSERT_TRUE(r.start().ok());
  r.pulses(4);
  ASSERT_TRUE(r.waitFrames(2));
  ASSERT_TRUE(r.waitCounter("frames_dropped_no_buffer", 2));
  EXPECT_EQ(r.frameCount(), 2u);  // both held here, so the pool is empty
  EXPECT_EQ(r.cam->pool()->exhausted(), 2u);
  EXPECT_GT(r.io->stats(test::kDev).dqbufs, 4u);  // the stream kept going meanwhile
  r.takeFrames();                                 // releases the buffers
  r.pulses(1);
  ASSERT_TRUE(r.waitFrames(1));
}

TEST(V4l2Streaming, DqbufEioIsCountedAndStreamingGoesOn) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  r.io->failDqbuf(test::kDev, EIO, 3);
  ASSERT_TRUE(r.waitCounter("dqbuf_errors", 3));
  r.pulses(2);
  ASSERT_TRUE(r.waitFrames(2));
  EXPECT_EQ(r.cam->state(), DeviceState::Ok);
  EXPECT_FALSE(r.backend->disconnected());
}

TEST(V4l2Streaming, DqbufEagainIsHarmless) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  r.io->failDqbuf(test::kDev, EAGAIN, 5);
  ASSERT_TRUE(r.waitCounter("dqbuf_eagain", 5));
  r.pulses(1);
  ASSERT_TRUE(r.waitFrames(1));
  EXPECT_EQ(r.counter("dqbuf_errors"), 0u);
}

TEST(V4l2Streaming, FramesTheDriverFlagsOrCutShortArriveCorrupt) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  r.io->flagErrorFrames(test::kDev, 1000);  // every frame from now on
  r.pulses(1);
  ASSERT_TRUE(r.waitFrames(1));
  EXPECT_EQ(r.takeFrames()[0].status, FrameStatus::Corrupt);
  r.io->flagErrorFrames(test::kDev, 0);
  r.io->shortFrames(test::kDev, 1000);
  r.pulses(1, 0);
  ASSERT_TRUE(r.waitFrames(1));
  const Frame f = std::move(r.takeFrames()[0]);
  EXPECT_EQ(f.status, FrameStatus::Corrupt);
  EXPECT_EQ(px(f, 3, 119), 0);  // the missing bottom half is zero
  EXPECT_EQ(r.counter("frames_corrupt"), 2u);
  EXPECT_GE(r.counter("frames_short"), 1u);
  EXPECT_GE(r.counter("frames_flagged_error"), 1u);
}

TEST(V4l2Streaming, NoFramesAtAllCountsTimeoutsAndExpiresPulses) {
  mock::MockUvcSpec spec;
  spec.transfer_ns = 60 * kSecond;  // the camera never completes a frame
  V4l2Rig r(spec);
  nlohmann::json p = baseParams();
  p["frame_timeout_ms"] = 50;
  ASSERT_TRUE(r.buildAndOpen(p).ok());
  ASSERT_TRUE(r.start().ok());
  r.pulses(1);
  ASSERT_TRUE(r.waitCounter("frame_timeouts", 1));
  ASSERT_TRUE(r.waitCounter("pulses_timed_out", 1));
  EXPECT_EQ(r.frameCount(), 0u);
}

TEST(V4l2Streaming, PendingPulsesAreBounded) {
  mock::MockUvcSpec spec;
  spec.transfer_ns = 60 * kSecond;
  V4l2Rig r(spec);
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  const TimeNs t = SteadyClock::instance().now();
  for (int i = 0; i < 70; ++i) r.bus.publish(t + i);
  EXPECT_EQ(r.counter("triggers_accepted"), 64u);
  EXPECT_EQ(r.counter("pulses_overflow"), 6u);
  r.cam->stop();
  EXPECT_EQ(r.counter("pulses_cancelled"), 64u);
}

TEST(V4l2Streaming, StopIsPromptAndNothingArrivesAfter) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  r.pulses(2);
  ASSERT_TRUE(r.waitFrames(2));
  const TimeNs t0 = SteadyClock::instance().now();
  r.cam->stop();
  EXPECT_LT(SteadyClock::instance().now() - t0, 200 * kMillisecond);
  const std::size_t n = r.frameCount();
  r.pulses(2, 15 * kMillisecond);
  std::this_thread::sleep_for(std::chrono::milliseconds(50));
  EXPECT_EQ(r.frameCount(), n);
  EXPECT_EQ(r.counter("triggers_while_stopped"), 2u);
  EXPECT_EQ(r.io->stats(test::kDev).streamoffs, 1);
  // And it starts again, its sequence going on from where it was (the
  // driver's restarts at 0).
  const std::uint64_t last = r.takeFrames().back().sequence;
  ASSERT_TRUE(r.start().ok());
  r.pulses(1);
  ASSERT_TRUE(r.waitFrames(1));
  EXPECT_GT(r.takeFrames()[0].sequence, last);
}

TEST(V4l2Streaming, CloseReleasesEveryMappingAndDescriptor) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  r.cam->close();
  const auto s = r.io->stats(test::kDev);
  EXPECT_EQ(s.open_fds, 0);
  EXPECT_EQ(s.mapped, 0);
  EXPECT_EQ(r.cam->state(), DeviceState::Closed);
  ASSERT_TRUE(r.cam->open().ok());  // and opens again
}

TEST(V4l2Faults, UnplugGoesDisconnectedAndRecoverBringsItBack) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  r.pulses(1);
  ASSERT_TRUE(r.waitFrames(1));
  r.io->unplug(test::kDev);
  ASSERT_TRUE(r.waitCounter("disconnects", 1));
  EXPECT_TRUE(r.backend->disconnected());
  EXPECT_FALSE(r.cam->linkUp());
  EXPECT_EQ(r.cam->state(), DeviceState::Disconnected);
  r.pulses(1);
  EXPECT_EQ(r.counter("triggers_while_disconnected"), 1u);
  // Still unplugged: recover fails and says why.
  Status st = r.cam->recover();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "disconnected");
  EXPECT_THAT(st.error().message, HasSubstr("recover: uvc0: open on /dev/video0 failed"));
  r.io->replug(test::kDev);
  st = r.cam->recover();
  ASSERT_TRUE(st.ok()) << st.error().message;
  EXPECT_EQ(r.cam->state(), DeviceState::Ok);
  EXPECT_EQ(r.counter("reopens"), 1u);
  // Re-negotiated on the fresh device.
  EXPECT_EQ(r.io->stats(test::kDev).exposure_auto, V4L2_EXPOSURE_MANUAL);
  EXPECT_EQ(r.io->stats(test::kDev).fourcc, static_cast<std::uint32_t>(V4L2_PIX_FMT_GREY));
  // It was streaming: it streams again by itself, into the same sink.
  r.takeFrames();
  r.pulses(2);
  ASSERT_TRUE(r.waitFrames(2));
}

TEST(V4l2Faults, UnplugThatFirstShowsAsEioIsStillDisconnected) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  ASSERT_TRUE(r.start().ok());
  r.io->unplug(test::kDev, /*queue_error_first=*/true);
  ASSERT_TRUE(r.waitCounter("disconnects", 1));
  EXPECT_EQ(r.counter("dqbuf_errors"), 1u);  // one EIO, then the node said ENODEV
  EXPECT_FALSE(r.cam->linkUp());
  EXPECT_EQ(r.cam->state(), DeviceState::Disconnected);
}

TEST(V4l2Faults, QueueErrorIsClearedByRestartingTheStream) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p["frame_timeout_ms"] = 60;
  ASSERT_TRUE(r.buildAndOpen(p).ok());
  ASSERT_TRUE(r.start().ok());
  r.io->queueError(test::kDev);
  ASSERT_TRUE(r.waitCounter("stream_restarts", 1));
  EXPECT_EQ(r.io->stats(test::kDev).streamons, 2);
  r.pulses(2);
  ASSERT_TRUE(r.waitFrames(2));
  EXPECT_EQ(r.cam->state(), DeviceState::Ok);
  EXPECT_FALSE(r.backend->disconnected());
}

TEST(V4l2Faults, StartWhileUnpluggedFailsDisconnected) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  r.io->unplug(test::kDev);
  Status st = r.start();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "disconnected");
  EXPECT_EQ(r.cam->state(), DeviceState::Disconnected);
}

TEST(V4l2Faults, RecoverRefusesADifferentCameraOnTheSameNode) {
  V4l2Rig r;
  ASSERT_TRUE(r.buildAndOpen().ok());
  r.io->unplug(test::kDev);
  mock::MockUvcSpec other;
  other.card = "Another Webcam";
  other.bus = "usb-0000:00:14.0-2";
  r.io->addDevice(test::kDev, other);
  Status st = r.start();  // the old descriptor is dead: that is how it is noticed
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(r.cam->state(), DeviceState::Disconnected);
  st = r.cam->recover();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "wrong_device");
  EXPECT_THAT(st.error().message, HasSubstr("\"Another Webcam\" at usb-0000:00:14.0-2"));
}

}  // namespace
}  // namespace polarig::drivers::v4l2
