// The aravis back end against the in-process sim/gige fake (real GVCP/GVSP
// over loopback): configuration and read-back, frames pixel-identical to the
// sim's rendering, counters, timestamps, software trigger, disconnect and
// recovery. Each test in its own network namespace (private_loopback.h).
#include <algorithm>
#include <cstring>
#include <thread>

#include "gige_fixture.h"
#include "private_loopback.h"

namespace polarig::aravistest {
namespace {

using namespace std::chrono_literals;

class GigeCamera : public ::testing::Test {
 protected:
  void SetUp() override {
    POLARIG_REQUIRE_PRIVATE_LOOPBACK();
    drivers::registerAravisBackends(registry);
  }
  drivers::BackendRegistry registry;
};

TEST_F(GigeCamera, OpensConfiguresAndReportsWhatIsLive) {
  SimWorld w;
  auto fake = makeFake(w, "127.0.0.21", "CFG1");
  ASSERT_TRUE(fake);
  AravisCam a = makeAravisCamera(registry, aravisConfig("cam0", aravisParams("127.0.0.21")));
  ASSERT_TRUE(a.cam) << a.error;
  const TimeNs t0 = SteadyClock::instance().now();
  ASSERT_TRUE(a.cam->open().ok());
  std::printf("open (connect, configure, read back, stream): %.1f ms\n", nsToMs(SteadyClock::instance().now() - t0));
  EXPECT_EQ(a.cam->state(), drivers::DeviceState::Ok);
  const nlohmann::json info = a.backend->info();
  EXPECT_EQ(info.at("serial"), "CFG1");
  EXPECT_EQ(info.at("protocol"), "GigE Vision");
  EXPECT_EQ(info.at("pixel_format"), "Mono16");
  EXPECT_EQ(info.at("width"), 160);
  EXPECT_EQ(info.at("height"), 120);
  EXPECT_EQ(info.at("trigger").at("mode"), "line");
  EXPECT_EQ(info.at("trigger").at("source"), "Line0");
  EXPECT_EQ(info.at("timestamp").at("source"), "host_realtime");
  EXPECT_EQ(info.at("packet_size"), 9000);
  EXPECT_EQ(info.at("socket_buffer").at("mode"), "fixed");
  EXPECT_EQ(info.at("payload_bytes"), 160 * 120 * 2);
  const auto m = a.cam->model();
  EXPECT_EQ(m.bit_depth, 12);
  EXPECT_EQ(m.exposure_ns, 5 * kMillisecond);
  a.cam->close();
}

TEST_F(GigeCamera, AutoTimestampFallsBackToSystemAndSaysSo) {
  SimWorld w;
  auto fake = makeFake(w, "127.0.0.22", "TS1");
  ASSERT_TRUE(fake);
  auto p = aravisParams("127.0.0.22");
  p.erase("timestamp");
  AravisCam a = makeAravisCamera(registry, aravisConfig("cam0", p));
  ASSERT_TRUE(a.cam->open().ok());
  const nlohmann::json ts = a.backend->info().at("timestamp");
  EXPECT_EQ(ts.at("source"), "system") << ts.dump();  // the fake camera has no timestamp latch
  EXPECT_TRUE(ts.contains("why"));
  a.cam->close();

  p["timestamp"] = "latch";
  AravisCam b = makeAravisCamera(registry, aravisConfig("cam1", p));
  const Status st = b.cam->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().field, "test: devices[cam1].params.timestamp") << st.error().message;
}

TEST_F(GigeCamera, CameraRejectionsNameTheField) {
  SimWorld w;
  auto fake = makeFake(w, "127.0.0.23", "RNG1");
  ASSERT_TRUE(fake);
  struct Case {
    const char* key;
    nlohmann::json value;
  };
  // Range checks are on: a region past the sensor, a gain the camera does
  // not have, a black level the camera has no feature for.
  for (const Case& c : {Case{"offset_x", 4000}, Case{"gain", 50}, Case{"black_level", 10}}) {
    auto p = aravisParams("127.0.0.23");
    p[c.key] = c.value;
    AravisCam a = makeAravisCamera(registry, aravisConfig("cam0", p));
    ASSERT_TRUE(a.cam) << a.error;
    const Status st = a.cam->open();
    ASSERT_FALSE(st.ok()) << c.key;
    EXPECT_EQ(st.error().field, std::string("test: devices[cam0].params.") + c.key) << st.error().message;
    EXPECT_NE(st.error().message.find("cam0"), std::string::npos) << st.error().message;
    EXPECT_EQ(a.cam->state(), drivers::DeviceState::Fault);
  }
  // Nobody at this address: a clear error, within a bounded time.
  AravisCam none = makeAravisCamera(registry, aravisConfig("cam9", aravisParams("127.0.0.29")));
  const TimeNs t0 = SteadyClock::instance().now();
  const Status st = none.cam->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "disconnected") << st.error().message;
  EXPECT_LT(SteadyClock::instance().now() - t0, 5 * kSecond);
}

// A World pulse: the fake renders under the physical state and emits over
// GVSP; the aravis camera's frame must equal a reference sim camera's
// rendering of the same pulse (same config, same seed) bit for bit.
TEST_F(GigeCamera, LineTriggeredFramesArePixelIdenticalToTheSim) {
  SimWorld w;
  auto fake = makeFake(w, "127.0.0.24", "PIX1");
  ASSERT_TRUE(fake);
  auto ref = std::move(sim::makeSimCamera(w.world, simCameraConfig("ref"))).value();
  ASSERT_TRUE(ref->open().ok());
  auto ref_pool = drivers::BufferPool::create(8, ref->model().frameBytes());
  FrameCollector ref_frames, frames;
  ASSERT_TRUE(ref->start(ref_frames.sink(), ref_pool).ok());

  AravisCam a = makeAravisCamera(registry, aravisConfig("cam0", aravisParams("127.0.0.24")));
  ASSERT_TRUE(a.cam->open().ok());
  ASSERT_TRUE(a.cam->start(frames.sink()).ok());
  std::this_thread::sleep_for(150ms);  // the fake camera polls for its first frame at 10 Hz

  const Pattern patterns[] = {Pattern::full(), Pattern::gradient(0, +1), Pattern::gradient(1, -1)};
  std::vector<TimeNs> fired;
  std::vector<double> latency_ms;
  for (std::size_t i = 0; i < std::size(patterns); ++i) {
    ASSERT_TRUE(w.light->setPattern(patterns[i], std::vector<float>(150, 1.0f)).ok());
    ASSERT_TRUE(w.pol->moveTo(i % 2 ? Polarization::Parallel : Polarization::Cross).ok());
    std::this_thread::sleep_for(25ms);  // light settled, polarizer arrived
    auto t = w.trig->fire();
    ASSERT_TRUE(t.ok());
    fired.push_back(t.value());
    ASSERT_TRUE(frames.waitFor(i + 1)) << "frame " << i << " did not arrive; fake: " << fake->counters().dump();
    ASSERT_TRUE(ref_frames.waitFor(i + 1));
    std::this_thread::sleep_for(10ms);
  }
  auto got = frames.take();
  auto want = ref_frames.take();
  ASSERT_EQ(got.size(), std::size(patterns));
  ASSERT_EQ(want.size(), std::size(patterns));
  const std::size_t bytes = 160 * 120 * 2;
  for (std::size_t i = 0; i < got.size(); ++i) {
    const auto& f = got[i];
    EXPECT_EQ(f.status, drivers::FrameStatus::Ok);
    EXPECT_EQ(f.width, 160);
    EXPECT_EQ(f.height, 120);
    EXPECT_EQ(f.bit_depth, 12);
    EXPECT_EQ(f.camera, "cam0");
    EXPECT_EQ(std::memcmp(f.pixels.data(), want[i].pixels.data(), bytes), 0)
        << "frame " << i << " differs; fake " << fake->counters().dump() << " cam "
        << a.cam->describe().at("counters").dump();
    // host_realtime: the fake stamps the sim's exposure start; the mapping
    // to the monotonic clock must land on it (within clock-read jitter).
    EXPECT_NEAR(static_cast<double>(f.timestamp_ns), static_cast<double>(want[i].timestamp_ns), 200e3);
    EXPECT_GE(f.timestamp_ns, fired[i]);
    EXPECT_LT(f.timestamp_ns - fired[i], 1 * kMillisecond);
    if (i > 0) {
      EXPECT_GT(f.timestamp_ns, got[i - 1].timestamp_ns);
    }
    latency_ms.push_back(nsToMs(f.delivered_ns - fired[i]));
  }
  // Not all black: the sim really rendered the head.
  const auto* px = reinterpret_cast<const std::uint16_t*>(got[0].pixels.data());
  EXPECT_GT(*std::max_element(px, px + 160 * 120), 1000);
  std::sort(latency_ms.begin(), latency_ms.end());
  std::printf("pulse to frame in hand (sim exposure 5 + readout 4 ms included): median %.2f ms, max %.2f ms; fake %s\n",
              latency_ms[latency_ms.size() / 2], latency_ms.back(), fake->counters().dump().c_str());

  const nlohmann::json c = a.cam->describe().at("counters");
  EXPECT_EQ(counter(c, "frames_delivered"), 3u) << c.dump();
  EXPECT_EQ(counter(c, "frames_received"), 3u);
  EXPECT_EQ(counter(c, "stream_n_completed_buffers"), 3u) << c.dump();
  EXPECT_EQ(counter(c, "stream_n_failures"), 0u);
  EXPECT_EQ(counter(c, "stream_n_missing_packets"), 0u);
  EXPECT_GT(counter(c, "watchdog_reads"), 0u);
  const nlohmann::json fc = fake->counters();
  EXPECT_EQ(counter(fc, "emitted"), 3u) << fc.dump();
  EXPECT_EQ(counter(fc, "frames_unrendered"), 0u);
  a.cam->stop();
  a.cam->close();
  ref->close();
}

// "aravis-software": the trigger back end writes TriggerSoftware on the open
// camera; a World pulse is not involved, so the fake emits a black frame,
// counted as unrendered by the fake; a World pulse with the camera in
// Software mode still gives the rendered frame.
TEST_F(GigeCamera, SoftwareTriggerThroughTheTriggerBackend) {
  SimWorld w;
  auto fake = makeFake(w, "127.0.0.25", "SW1");
  ASSERT_TRUE(fake);
  AravisCam a = makeAravisCamera(registry, aravisConfig("camS", aravisParams("127.0.0.25", "software")));
  ASSERT_TRUE(a.cam->open().ok());
  EXPECT_EQ(a.backend->info().at("trigger").at("source"), "Software");
  FrameCollector frames;
  ASSERT_TRUE(a.cam->start(frames.sink()).ok());
  std::this_thread::sleep_for(150ms);

  drivers::DeviceConfig tc;
  tc.id = "swtrig";
  tc.kind = drivers::DeviceKind::Trigger;
  tc.backend = "aravis-software";
  tc.params = {{"cameras", {"camS"}}};
  tc.where = "test: swtrig";
  auto trig = registry.makeTrigger(tc);
  ASSERT_TRUE(trig.ok()) << trig.error().message;
  drivers::TriggerOutput out("swtrig", "aravis-software", {}, std::move(trig).value());
  ASSERT_TRUE(out.open().ok());
  std::vector<double> latency_ms;
  for (int i = 0; i < 10; ++i) {
    auto t = out.fire();
    ASSERT_TRUE(t.ok()) << t.error().message;
    ASSERT_TRUE(frames.waitFor(1)) << "frame " << i;
    auto fs = frames.take();
    ASSERT_EQ(fs.size(), 1u) << "one frame per trigger";
    latency_ms.push_back(nsToMs(fs.back().delivered_ns - t.value()));
    std::this_thread::sleep_for(5ms);
  }
  std::sort(latency_ms.begin(), latency_ms.end());
  std::printf("software trigger to frame in hand: median %.2f ms, max %.2f ms\n", latency_ms[latency_ms.size() / 2],
              latency_ms.back());
  const nlohmann::json c = a.cam->describe().at("counters");
  EXPECT_EQ(counter(c, "software_triggers"), 10u) << c.dump();
  EXPECT_GE(counter(fake->counters(), "frames_unrendered"), 10u);

  // A World pulse reaches a Software-mode camera too (the fake pokes it).
  ASSERT_TRUE(w.light->setPattern(Pattern::full(), std::vector<float>(150, 1.0f)).ok());
  std::this_thread::sleep_for(5ms);
  ASSERT_TRUE(w.trig->fire().ok());
  ASSERT_TRUE(frames.waitFor(1));
  auto f = frames.take();
  const auto* px = reinterpret_cast<const std::uint16_t*>(f.at(0).pixels.data());
  EXPECT_GT(*std::max_element(px, px + 160 * 120), 1000);

  // An unknown or closed camera: a clear error naming it.
  drivers::DeviceConfig bad = tc;
  bad.params = {{"cameras", {"camS", "nope"}}};
  auto trig2 = registry.makeTrigger(bad);
  ASSERT_TRUE(trig2.ok());
  auto r = trig2.value()->fire();
  ASSERT_FALSE(r.ok());
  EXPECT_NE(r.error().message.find("nope"), std::string::npos) << r.error().message;
  a.cam->stop();
  a.cam->close();
  auto r2 = out.fire();
  EXPECT_FALSE(r2.ok());
}

// The camera vanishes mid-stream: the back end says so within the watchdog
// bound, the wrapper goes Disconnected, recover() fails while it is gone;
// once it is back, recover() reconnects, re-applies and verifies the whole
// configuration, restarts acquisition, and frames flow again.
TEST_F(GigeCamera, DisconnectIsDetectedAndRecoverRestoresTheStream) {
  SimWorld w;
  auto fake = makeFake(w, "127.0.0.26", "DIS1");
  ASSERT_TRUE(fake);
  AravisCam a = makeAravisCamera(registry, aravisConfig("cam0", aravisParams("127.0.0.26")));
  ASSERT_TRUE(a.cam->open().ok());
  FrameCollector frames;
  ASSERT_TRUE(a.cam->start(frames.sink()).ok());
  std::this_thread::sleep_for(150ms);
  ASSERT_TRUE(w.trig->fire().ok());
  ASSERT_TRUE(frames.waitFor(1)) << fake->counters().dump();
  frames.take();

  const TimeNs gone = SteadyClock::instance().now();
  fake.reset();  // the camera leaves the network
  constexpr TimeNs kBound = 3 * kSecond;  // watchdog 100 ms + Aravis's GVCP retries
  while (!a.backend->disconnected() && SteadyClock::instance().now() - gone < kBound)
    std::this_thread::sleep_for(10ms);
  const TimeNs detected = SteadyClock::instance().now() - gone;
  ASSERT_TRUE(a.backend->disconnected()) << "not detected within " << nsToMs(kBound) << " ms";
  std::printf("vanished camera detected after %.0f ms\n", nsToMs(detected));
  EXPECT_FALSE(a.cam->linkUp());
  EXPECT_EQ(a.cam->state(), drivers::DeviceState::Disconnected);

  const Status while_gone = a.cam->recover();
  EXPECT_FALSE(while_gone.ok());
  EXPECT_EQ(a.cam->state(), drivers::DeviceState::Disconnected);

  fake = makeFake(w, "127.0.0.26", "DIS1");  // back, with power-on defaults (Mono16 set by the sim, trigger off)
  ASSERT_TRUE(fake);
  const TimeNs r0 = SteadyClock::instance().now();
  const Status st = a.cam->recover();
  ASSERT_TRUE(st.ok()) << st.error().message;
  std::printf("recover (reconnect, re-apply, verify, restart stream): %.1f ms\n",
              nsToMs(SteadyClock::instance().now() - r0));
  EXPECT_EQ(a.cam->state(), drivers::DeviceState::Ok);
  EXPECT_FALSE(a.backend->disconnected());
  EXPECT_EQ(a.backend->info().at("trigger").at("source"), "Line0");
  std::this_thread::sleep_for(150ms);
  for (int i = 0; i < 3; ++i) {
    ASSERT_TRUE(w.trig->fire().ok());
    ASSERT_TRUE(frames.waitFor(static_cast<std::size_t>(i + 1))) << "after recover, frame " << i;
    std::this_thread::sleep_for(15ms);
  }
  const nlohmann::json c = a.cam->describe().at("counters");
  EXPECT_EQ(counter(c, "reconnects"), 1u) << c.dump();
  EXPECT_EQ(counter(c, "recoveries"), 1u);
  EXPECT_GE(counter(c, "stream_n_completed_buffers"), 4u) << c.dump();  // summed over both streams
  a.cam->stop();
  a.cam->close();
}

}  // namespace
}  // namespace polarig::aravistest
