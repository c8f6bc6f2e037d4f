// A whole take through the real driver: a Rig with sim light, sim polarizer,
// sim trigger (its pulse goes on the World bus), and a stereo pair of aravis
// cameras at 127.0.0.2 and 127.0.0.3, each a sim/gige fake GigE camera that
// renders on the pulse and sends the frame over GVSP. The sequencer runs
// polarized-gradient-15, the TakeRecorder writes the take, reconstructTake
// builds the maps. The same take on the sim-only path (backend "sim", same
// world, same camera seeds) must give identical pixels and therefore the
// same normal errors against the sim's truth; both are held to the guards of
// tests/unit/reconstruction/sim_accuracy_test.cpp.
#include <filesystem>
#include <fstream>
#include <thread>

#include <opencv2/imgcodecs.hpp>

#include "../reconstruction/sphere.h"
#include "gige_fixture.h"
#include "polarig/config/rig_config.h"
#include "polarig/reconstruction/reconstruct.h"
#include "polarig/sequencer/sequencer.h"
#include "polarig/sim/backends.h"
#include "polarig/storage/session_store.h"
#include "private_loopback.h"

namespace polarig::aravistest {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;

// Both cameras frontal, the second 3 cm to the side (same intrinsics).
drivers::CameraCalibration cameraCalibration(int i) {
  drivers::CameraCalibration c = frontalCalibration(160, 120);
  c.translation[0] = 0.03 * i;
  return c;
}

nlohmann::json simParams(int i) {
  nlohmann::json p = simCameraParams();
  p["seed"] = 42 + i;
  return p;
}

class Recorder final : public sequencer::TakeObserver {
 public:
  explicit Recorder(storage::TakeRecorder& r) : rec_(r) {}
  void onTakeStarted(const sequencer::Plan&, TimeNs) override {}
  void onShotCaptured(sequencer::ShotCapture&& shot) override {
    storage::TakeRecorder::ShotIn in;
    in.index = shot.index;
    in.pattern = shot.spec.pattern.name();
    in.polarization = toString(shot.spec.polarization);
    in.file_stem = shot.spec.fileStem(shot.index);
    in.trigger_time_ns = shot.trigger_ns;
    {
      std::lock_guard<std::mutex> g(mutex_);
      for (const auto& f : shot.frames) {
        const auto* b = f.pixels.data();
        pixels_[{shot.index, f.camera}] = std::vector<std::uint8_t>(b, b + static_cast<std::size_t>(f.width) * f.height * 2);
      }
    }
    in.frames = std::move(shot.frames);
    rec_.addShot(std::move(in), [](const nlohmann::json&, const std::optional<Error>& e) {
      if (e) ADD_FAILURE() << "storage: " << e->message;
    });
  }
  void onShotFailed(int index, int attempt, const Error& why) override {
    std::lock_guard<std::mutex> g(mutex_);
    ++failed_;
    std::printf("shot %d attempt %d failed: %s\n", index, attempt, why.message.c_str());
  }
  void onTakeEnded(const sequencer::TakeOutcome& o) override {
    std::lock_guard<std::mutex> g(mutex_);
    status_ = o.status;
    if (o.error) error_ = o.error->message;
    ended_ = true;
  }
  std::map<std::pair<int, std::string>, std::vector<std::uint8_t>> pixels() {
    std::lock_guard<std::mutex> g(mutex_);
    return pixels_;
  }
  std::mutex mutex_;
  bool ended_ = false;
  int failed_ = 0;
  sequencer::TakeStatus status_ = sequencer::TakeStatus::Failed;
  std::string error_;

 private:
  storage::TakeRecorder& rec_;
  std::map<std::pair<int, std::string>, std::vector<std::uint8_t>> pixels_;
};

struct TakeRun {
  fs::path take;
  std::map<std::pair<int, std::string>, std::vector<std::uint8_t>> pixels;
  nlohmann::json counters;  // cameras' describe() counters
  double seconds = 0;
};

// One polarized-gradient-15 take; `aravis` picks the camera back end.
TakeRun runTake(bool aravis, const fs::path& root) {
  TakeRun out;
  const std::vector<Vec3> leds = fibonacciLeds(150);
  drivers::BackendRegistry reg;
  auto world = sim::registerBackends(reg, SteadyClock::instance(), leds, {{"seed", 7}});
  drivers::registerAravisBackends(reg);

  std::vector<std::unique_ptr<sim::gige::FakeGigeCamera>> fakes;
  std::vector<drivers::DeviceConfig> devices;
  for (int i = 0; i < 2; ++i) {
    const std::string id = "cam" + std::to_string(i);
    const std::string address = "127.0.0." + std::to_string(2 + i);
    if (aravis) {
      sim::gige::FakeGigeOptions o;
      o.address = address;
      o.serial = "STEREO" + std::to_string(i);
      o.camera = simCameraConfig(id, simParams(i), cameraCalibration(i));
      auto f = sim::gige::FakeGigeCamera::create(world, o);
      EXPECT_TRUE(f.ok()) << (f.ok() ? "" : f.error().message);
      if (!f.ok()) return out;
      fakes.push_back(std::move(f).value());
      devices.push_back(aravisConfig(id, aravisParams(address), cameraCalibration(i)));
    } else {
      devices.push_back(simCameraConfig(id, simParams(i), cameraCalibration(i)));
    }
    devices.back().pool_frames = 8;
    devices.back().timing.latency_ns = 50 * kMicrosecond;
    // The fake camera may hold its first frame after AcquisitionStart up to
    // 100 ms (it polls at 10 Hz until it has streamed once): allow for it, as
    // a rig config allows for a camera's worst case. Same on both paths.
    devices.back().timing.timeout_ns = 500 * kMillisecond;
  }
  auto add = [&](const char* id, drivers::DeviceKind k, TimeNs latency) {
    drivers::DeviceConfig c;
    c.id = id;
    c.kind = k;
    c.backend = "sim";
    c.timing.latency_ns = latency;
    c.where = std::string("test: ") + id;
    devices.push_back(c);
  };
  add("light", drivers::DeviceKind::Light, 2 * kMillisecond);
  add("pol", drivers::DeviceKind::Polarizer, 20 * kMillisecond);
  add("trig", drivers::DeviceKind::Trigger, 0);
  auto rig = drivers::Rig::build(devices, leds, reg);
  EXPECT_TRUE(rig.ok()) << (rig.ok() ? "" : rig.error().message);
  if (!rig.ok()) return out;
  Status opened = rig.value()->openAll();
  EXPECT_TRUE(opened.ok()) << (opened.ok() ? "" : opened.error().message);
  if (!opened.ok()) return out;

  storage::FrameWriter writer({storage::FrameFormat::Pgm, 2, false, {}});
  storage::SessionStore store(root / (aravis ? "aravis" : "sim"), writer);
  EXPECT_TRUE(store.init().ok());
  EXPECT_TRUE(store.openSession("emily", {{"operator", "test"}}).ok());
  const auto protocols = config::shippedProtocols(static_cast<int>(leds.size()));
  const CaptureProtocol& protocol = protocols.at("polarized-gradient-15");

  sequencer::SequencerOptions so;
  so.realtime_priority = 0;
  so.timestamp_tolerance_ns = 2 * kMillisecond;
  sequencer::Sequencer seq(*rig.value(), SteadyClock::instance(), so);

  storage::TakeHeader header;
  header.expression = "neutral";
  nlohmann::json shots = nlohmann::json::array();
  for (const auto& s : protocol.shots) shots.push_back({{"pattern", s.pattern.name()}, {"polarization", toString(s.polarization)}});
  header.protocol = {{"name", protocol.name}, {"shots", shots}};
  header.leds = nlohmann::json::array();
  for (const auto& w : leds) header.leds.push_back({w[0], w[1], w[2]});
  header.cameras = nlohmann::json::array();
  for (drivers::Camera* c : rig.value()->cameras()) {
    const auto m = c->model();
    const auto& k = m.calibration;
    header.cameras.push_back({{"id", c->id()}, {"width", k.width}, {"height", k.height},
                              {"pixel_format", m.pixel_format}, {"bit_depth", m.bit_depth},
                              {"black_level", m.black_level},
                              {"intrinsics", {{"fx", k.fx}, {"fy", k.fy}, {"cx", k.cx}, {"cy", k.cy}}},
                              {"rotation", k.rotation}, {"translation", k.translation},
                              {"backend", c->backendName()}, {"exposure_ms", nsToMs(m.exposure_ns)},
                              {"readout_ms", nsToMs(m.readout_ns)}});
  }
  header.plan = seq.preview(protocol).toJson();
  auto recorder = store.beginTake(header);
  EXPECT_TRUE(recorder.ok());
  if (!recorder.ok()) return out;
  out.take = recorder.value()->path();
  Recorder obs(*recorder.value());

  EXPECT_TRUE(seq.start().ok());
  // The fake camera polls for its first frame at 10 Hz after AcquisitionStart.
  if (aravis) std::this_thread::sleep_for(200ms);
  const TimeNs t0 = SteadyClock::instance().now();
  EXPECT_TRUE(seq.startTake({"t1", protocol, false}, &obs).ok());
  EXPECT_TRUE(seq.waitIdle(SteadyClock::instance().now() + 30 * kSecond)) << "take did not end";
  out.seconds = nsToMs(SteadyClock::instance().now() - t0) / 1000.0;
  {
    std::lock_guard<std::mutex> g(obs.mutex_);
    EXPECT_TRUE(obs.ended_);
    EXPECT_EQ(obs.status_, sequencer::TakeStatus::Complete) << obs.error_;
  }
  // The sim path carries the truth; the aravis path's truth is the same.
  for (drivers::Camera* c : rig.value()->cameras())
    for (const auto& a : c->takeAttachments()) EXPECT_TRUE(recorder.value()->addAttachment(a.relative_path, a.bytes).ok());
  EXPECT_TRUE(recorder.value()->finish("complete", {}).ok());
  out.pixels = obs.pixels();
  out.counters = nlohmann::json::object();
  for (drivers::Camera* c : rig.value()->cameras()) out.counters[c->id()] = c->describe().at("counters");
  seq.shutdown();
  rig.value()->closeAll();
  return out;
}

TEST(WholeTake, StereoAravisTakeReconstructsLikeTheSimPath) {
  POLARIG_REQUIRE_PRIVATE_LOOPBACK();
  char tmpl[] = "/tmp/polarig-aravis-take.XXXXXX";
  const fs::path root = ::mkdtemp(tmpl);
  const TakeRun sim_run = runTake(false, root);
  const TakeRun arv_run = runTake(true, root);
  ASSERT_FALSE(sim_run.take.empty());
  ASSERT_FALSE(arv_run.take.empty());
  std::printf("take: sim path %.2f s, aravis path %.2f s; aravis counters %s\n", sim_run.seconds, arv_run.seconds,
              arv_run.counters.dump().c_str());

  // Identical pixels, shot by shot, camera by camera.
  ASSERT_EQ(sim_run.pixels.size(), 30u);
  ASSERT_EQ(arv_run.pixels.size(), 30u);
  for (const auto& [key, px] : sim_run.pixels) {
    auto it = arv_run.pixels.find(key);
    ASSERT_NE(it, arv_run.pixels.end()) << key.first << " " << key.second;
    EXPECT_TRUE(it->second == px) << "shot " << key.first << " " << key.second << " differs";
  }

  reconstruction::ReconOptions opt;
  auto rs = reconstruction::reconstructTake(sim_run.take, opt);
  auto ra = reconstruction::reconstructTake(arv_run.take, opt);
  ASSERT_TRUE(rs.ok()) << rs.error().message;
  ASSERT_TRUE(ra.ok()) << ra.error().message;
  for (const char* cam : {"cam0", "cam1"}) {
    const fs::path td = sim_run.take / "truth" / cam;
    const cv::Mat tn = recontest::readExr(td / "normal.exr"), ta = recontest::readExr(td / "albedo_diffuse.exr");
    const cv::Mat tm = cv::imread((td / "mask.png").string(), cv::IMREAD_UNCHANGED);
    ASSERT_FALSE(tn.empty() || tm.empty()) << td;
    const std::size_t truth_px = static_cast<std::size_t>(cv::countNonZero(tm));
    double errs[2][2] = {};
    int k = 0;
    for (const fs::path& take : {sim_run.take, arv_run.take}) {
      const fs::path rd = take / "recon" / cam;
      const cv::Mat rm = cv::imread((rd / "mask.png").string(), cv::IMREAD_UNCHANGED);
      ASSERT_FALSE(rm.empty()) << rd;
      const auto d = recontest::angularError(recontest::readExr(rd / "normal_diffuse.exr"), tn, rm, tm);
      const auto s = recontest::angularError(recontest::readExr(rd / "normal_specular.exr"), tn, rm, tm);
      const double cv = recontest::ratioCv(recontest::readExr(rd / "albedo_diffuse.exr"), ta, rm, tm);
      errs[k][0] = d.mean_deg;
      errs[k][1] = s.mean_deg;
      std::printf("%s %s: diffuse %.3f deg, specular %.3f deg, albedo cv %.4f, scored %zu of %zu truth px\n",
                  k ? "aravis" : "sim   ", cam, d.mean_deg, s.mean_deg, cv, d.pixels, truth_px);
      // sim_accuracy_test's guards for polarized-gradient-15.
      EXPECT_LE(d.mean_deg, 2.1) << cam;
      EXPECT_LE(s.mean_deg, 4.7) << cam;
      EXPECT_LE(cv, 0.02) << cam;
      EXPECT_GT(d.pixels, truth_px / 2) << cam;
      ++k;
    }
    EXPECT_EQ(errs[0][0], errs[1][0]) << cam << ": same pixels must give the same diffuse error";
    EXPECT_EQ(errs[0][1], errs[1][1]) << cam << ": same pixels must give the same specular error";
  }
  fs::remove_all(root);
}

}  // namespace
}  // namespace polarig::aravistest
