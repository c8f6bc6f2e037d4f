// The "v4l2" camera in the conformance suite over the mocked UVC camera
// (drivers/v4l2/mock): Y16 with 12 significant bits, 100 fps, 2 ms manual
// exposure, pulses from the "v4l2_software" trigger on a private pulse bus.
#include <thread>

#include "camera_conformance.h"
#include "polarig/drivers/registry.h"
#include "polarig/drivers/v4l2/backends.h"
#include "polarig/drivers/v4l2/mock_uvc.h"

namespace polarig::conformance {
namespace {

constexpr TimeNs kPeriod = 10 * kMillisecond;

class MockedV4l2CameraUnderTest final : public CameraUnderTest {
 public:
  Status build(std::size_t pool_frames) {
    io_ = std::make_shared<drivers::v4l2::mock::MockUvcIo>();
    io_->addDevice("/dev/video0");
    drivers::registerV4l2Backends(registry_, drivers::v4l2::V4l2Options{io_, &bus_});
    cal_.width = 160;
    cal_.height = 120;
    cal_.fx = cal_.fy = 256;
    cal_.cx = 79.5;
    cal_.cy = 59.5;
    drivers::DeviceConfig c;
    c.id = "uvc_cam";
    c.kind = drivers::DeviceKind::Camera;
    c.backend = "v4l2";
    c.params = {{"device", "/dev/video0"}, {"pixel_format", "Y16 "},
                {"bit_depth", 12},         {"fps", 100},
                {"exposure_us", 2000},     {"buffers", 16}};
    // 16 buffers ride out the ~100 ms thread stalls this shared VM has.
    c.calibration = cal_;
    c.pool_frames = pool_frames;
    c.where = "conformance: v4l2 camera";
    auto b = registry_.makeCamera(c);
    if (!b) return std::move(b).error();
    cam_ = std::make_unique<drivers::Camera>(c.id, c.backend, c.timing, std::move(b).value(),
                                             c.pool_frames);
    drivers::DeviceConfig t;
    t.id = "pulse";
    t.kind = drivers::DeviceKind::Trigger;
    t.backend = "v4l2_software";
    t.where = "conformance: software pulse";
    auto tb = registry_.makeTrigger(t);
    if (!tb) return std::move(tb).error();
    trig_ =
        std::make_unique<drivers::TriggerOutput>(t.id, t.backend, t.timing, std::move(tb).value());
    if (Status st = trig_->open(); !st) return st;
    return cam_->open();
  }
  ~MockedV4l2CameraUnderTest() override {
    cam_->stop();
    cam_->close();
    trig_->close();
  }

  drivers::Camera& camera() override { return *cam_; }
  drivers::CameraCalibration calibration() const override { return cal_; }
  Result<std::vector<TimeNs>> deliverPulses(int n) override {
    std::vector<TimeNs> out;
    for (int i = 0; i < n; ++i) {
      if (i > 0) std::this_thread::sleep_for(std::chrono::nanoseconds(timing().pulse_interval_ns));
      auto r = trig_->fire();
      if (!r) return std::move(r).error();
      out.push_back(r.value());
    }
    return out;
  }
  ConformanceTiming timing() const override {
    ConformanceTiming t;
    t.pulse_interval_ns = 2 * kPeriod + 5 * kMillisecond;  // each pulse its own exposure
    t.frame_deadline_ns = 2 * kSecond;
    // Software capture: the first exposure starting at or after the pulse,
    // so up to one frame interval later (plus scheduling slack).
    t.timestamp_before_ns = 0;
    t.timestamp_after_ns = kPeriod + 3 * kMillisecond;
    t.stop_deadline_ns = 200 * kMillisecond;
    return t;
  }

 private:
  std::shared_ptr<drivers::v4l2::mock::MockUvcIo> io_;
  drivers::v4l2::PulseBus bus_;
  drivers::BackendRegistry registry_;
  drivers::CameraCalibration cal_;
  std::unique_ptr<drivers::Camera> cam_;
  std::unique_ptr<drivers::TriggerOutput> trig_;
};

CameraFactory v4l2Factory() {
  return {"v4l2_mocked_seam",
          [](std::size_t pool_frames) -> Result<std::unique_ptr<CameraUnderTest>> {
            auto c = std::make_unique<MockedV4l2CameraUnderTest>();
            if (Status st = c->build(pool_frames); !st) return std::move(st).error();
            return std::unique_ptr<CameraUnderTest>(std::move(c));
          }};
}

}  // namespace

INSTANTIATE_TEST_SUITE_P(V4l2, CameraConformance, ::testing::Values(v4l2Factory()), factoryName);

}  // namespace polarig::conformance
