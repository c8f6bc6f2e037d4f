// The checks every camera back end must pass (docs/backends/conformance.md).
// Each back end's instantiation lives in its own <name>_conformance.cpp.
#include "camera_conformance.h"

#include <thread>

namespace polarig::conformance {

std::unique_ptr<CameraUnderTest> CameraConformance::build(std::size_t pool_frames) {
  auto r = GetParam().make(pool_frames);
  if (!r) {
    ADD_FAILURE() << GetParam().name << ": cannot build the camera: " << r.error().message;
    return nullptr;
  }
  return std::move(r).value();
}

namespace {

TimeNs now() { return SteadyClock::instance().now(); }

std::uint64_t counter(drivers::Camera& cam, const std::string& name) {
  const auto c = cam.describe()["counters"];
  return c.contains(name) ? c[name].get<std::uint64_t>() : 0;
}

// Polls a counter until it reaches `value` or `deadline_ns` passes.
bool waitCounter(drivers::Camera& cam, const std::string& name, std::uint64_t value,
                 TimeNs deadline_ns) {
  const TimeNs end = now() + deadline_ns;
  while (now() < end) {
    if (counter(cam, name) >= value) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  return counter(cam, name) >= value;
}

}  // namespace

TEST_P(CameraConformance, OpensClosesAndOpensAgain) {
  auto cut = build();
  ASSERT_TRUE(cut);
  drivers::Camera& cam = cut->camera();
  EXPECT_EQ(cam.state(), drivers::DeviceState::Ok);
  cam.close();
  EXPECT_EQ(cam.state(), drivers::DeviceState::Closed);
  Status st = cam.open();
  ASSERT_TRUE(st.ok()) << st.error().message;
  EXPECT_EQ(cam.state(), drivers::DeviceState::Ok);
  // And it works after the second open.
  FrameCollector frames;
  st = cam.start(frames.sink());
  ASSERT_TRUE(st.ok()) << st.error().message;
  ASSERT_TRUE(cut->deliverPulses(1).ok());
  EXPECT_TRUE(frames.waitFor(1, cut->timing().frame_deadline_ns))
      << "no frame after close and open";
  cam.stop();
  cam.close();
  EXPECT_EQ(cam.state(), drivers::DeviceState::Closed);
}

TEST_P(CameraConformance, ModelIsSane) {
  auto cut = build();
  ASSERT_TRUE(cut);
  const drivers::CameraModel m = cut->camera().model();
  const drivers::CameraCalibration cal = cut->calibration();
  EXPECT_EQ(m.calibration.width, cal.width);
  EXPECT_EQ(m.calibration.height, cal.height);
  EXPECT_GT(m.calibration.width, 0);
  EXPECT_GT(m.calibration.height, 0);
  EXPECT_GE(m.bit_depth, 8);
  EXPECT_LE(m.bit_depth, 16);
  EXPECT_EQ(m.frameBytes(), static_cast<std::size_t>(cal.width) * cal.height * 2);
  EXPECT_GT(m.exposure_ns, 0);
  EXPECT_GE(m.readout_ns, 0);
  EXPECT_GE(m.trigger_to_exposure_ns, 0);
  EXPECT_GE(m.black_level, 0);
  EXPECT_LT(m.black_level, 1 << m.bit_depth);
  EXPECT_FALSE(m.pixel_format.empty());
}

TEST_P(CameraConformance, PulsesGiveFramesInOrderNearThePulse) {
  auto cut = build();
  ASSERT_TRUE(cut);
  drivers::Camera& cam = cut->camera();
  const drivers::CameraModel m = cam.model();
  const ConformanceTiming t = cut->timing();
  FrameCollector frames;
  Status st = cam.start(frames.sink());
  ASSERT_TRUE(st.ok()) << st.error().message;
  constexpr int kPulses = 6;
  auto pulses = cut->deliverPulses(kPulses);
  ASSERT_TRUE(pulses.ok()) << pulses.error().message;
  ASSERT_EQ(pulses->size(), static_cast<std::size_t>(kPulses));
  ASSERT_TRUE(frames.waitFor(kPulses, t.frame_deadline_ns))
      << "got " << frames.count() << " of " << kPulses << " frames";
  cam.stop();
  const auto got = frames.take();
  ASSERT_EQ(got.size(), static_cast<std::size_t>(kPulses)) << "one frame per pulse, no more";
  const std::uint32_t max_value = (1u << m.bit_depth) - 1;
  for (std::size_t i = 0; i < got.size(); ++i) {
    const drivers::Frame& f = got[i];
    const TimeNs pulse = (*pulses)[i];
    SCOPED_TRACE("frame " + std::to_string(i));
    EXPECT_EQ(f.camera, cam.id());
    EXPECT_EQ(f.status, drivers::FrameStatus::Ok);
    EXPECT_EQ(f.width, m.calibration.width);
    EXPECT_EQ(f.height, m.calibration.height);
    EXPECT_EQ(f.bit_depth, m.bit_depth);
    ASSERT_TRUE(f.pixels);
    ASSERT_GE(f.pixels.size(), m.frameBytes());
    EXPECT_GE(f.timestamp_ns, pulse - t.timestamp_before_ns);
    EXPECT_LE(f.timestamp_ns, pulse + t.timestamp_after_ns);
    EXPECT_GE(f.delivered_ns, f.timestamp_ns);
    if (i > 0) {
      EXPECT_GT(f.sequence, got[i - 1].sequence);
      EXPECT_GT(f.timestamp_ns, got[i - 1].timestamp_ns);
    }
    const auto* px = reinterpret_cast<const std::uint16_t*>(f.pixels.data());
    const std::size_t n = static_cast<std::size_t>(f.width) * f.height;
    std::uint32_t vmax = 0;
    for (std::size_t k = 0; k < n; ++k) vmax = std::max<std::uint32_t>(vmax, px[k]);
    EXPECT_LE(vmax, max_value) << "a pixel above 2^bit_depth - 1";
  }
}

TEST_P(CameraConformance, StopIsPromptAndNoFrameArrivesAfterIt) {
  auto cut = build();
  ASSERT_TRUE(cut);
  drivers::Camera& cam = cut->camera();
  const ConformanceTiming t = cut->timing();
  FrameCollector frames;
  ASSERT_TRUE(cam.start(frames.sink()).ok());
  ASSERT_TRUE(cut->deliverPulses(2).ok());
  // Stop with the last exposure possibly still in flight.
  const TimeNs t0 = now();
  cam.stop();
  const TimeNs took = now() - t0;
  frames.markStopped();
  EXPECT_LT(took, t.stop_deadline_ns) << "stop() took " << nsToMs(took) << " ms";
  (void)cut->deliverPulses(2);  // pulses to a stopped camera make no frames
  std::this_thread::sleep_for(
      std::chrono::nanoseconds(std::min<TimeNs>(t.frame_deadline_ns, 300 * kMillisecond)));
  EXPECT_EQ(frames.framesAfterStop(), 0u) << "a frame arrived after stop() returned";
  // And it starts again.
  frames.take();
  FrameCollector again;
  ASSERT_TRUE(cam.start(again.sink()).ok());
  ASSERT_TRUE(cut->deliverPulses(1).ok());
  EXPECT_TRUE(again.waitFor(1, t.frame_deadline_ns)) << "no frame after stop and start";
  cam.stop();
}

TEST_P(CameraConformance, PoolExhaustionDropsAndCountsInsteadOfBlocking) {
  auto cut = build(/*pool_frames=*/2);
  ASSERT_TRUE(cut);
  drivers::Camera& cam = cut->camera();
  const ConformanceTiming t = cut->timing();
  FrameCollector frames;  // holds every frame, so the pool runs dry
  ASSERT_TRUE(cam.start(frames.sink()).ok());
  const TimeNs t0 = now();
  ASSERT_TRUE(cut->deliverPulses(4).ok());
  ASSERT_TRUE(frames.waitFor(2, t.frame_deadline_ns));
  EXPECT_TRUE(waitCounter(cam, "frames_dropped_no_buffer", 2, t.frame_deadline_ns))
      << cam.describe()["counters"].dump();
  EXPECT_LT(now() - t0,
            4 * t.pulse_interval_ns + 2 * t.frame_deadline_ns);  // nothing waited on the pool
  EXPECT_EQ(frames.count(), 2u);
  EXPECT_GE(cam.pool()->exhausted(), 2u);
  frames.take();  // releases the buffers: frames flow again
  ASSERT_TRUE(cut->deliverPulses(1).ok());
  EXPECT_TRUE(frames.waitFor(1, t.frame_deadline_ns));
  cam.stop();
}

TEST_P(CameraConformance, DescribeHasStateInfoAndCounters) {
  auto cut = build();
  ASSERT_TRUE(cut);
  drivers::Camera& cam = cut->camera();
  FrameCollector frames;
  ASSERT_TRUE(cam.start(frames.sink()).ok());
  ASSERT_TRUE(cut->deliverPulses(1).ok());
  ASSERT_TRUE(frames.waitFor(1, cut->timing().frame_deadline_ns));
  cam.stop();
  const nlohmann::json d = cam.describe();
  EXPECT_EQ(d["id"], cam.id());
  EXPECT_EQ(d["kind"], "camera");
  EXPECT_EQ(d["backend"], cam.backendName());
  EXPECT_EQ(d["state"], "ok");
  ASSERT_TRUE(d["info"].is_object());
  EXPECT_TRUE(d["info"].contains("model")) << d["info"].dump();
  ASSERT_TRUE(d["counters"].is_object());
  EXPECT_GE(counter(cam, "start_calls"), 1u);
  EXPECT_EQ(counter(cam, "frames_delivered"), 1u);
}

}  // namespace polarig::conformance
