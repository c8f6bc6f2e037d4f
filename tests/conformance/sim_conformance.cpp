// The sim camera in the conformance suite: real time, test-pattern render,
// pulses from the sim trigger over the shared world's trigger bus.
#include <thread>

#include "camera_conformance.h"
#include "polarig/drivers/registry.h"
#include "polarig/sim/backends.h"

namespace polarig::conformance {
namespace {

class SimCameraUnderTest final : public CameraUnderTest {
 public:
  Status build(std::size_t pool_frames) {
    world_ = sim::registerBackends(registry_, SteadyClock::instance(), {{0, 0, 1}, {0, 1, 0}},
                                   {{"seed", 1}});
    cal_.width = 160;
    cal_.height = 120;
    cal_.fx = cal_.fy = 256;
    cal_.cx = 79.5;
    cal_.cy = 59.5;
    drivers::DeviceConfig c;
    c.id = "sim_cam";
    c.kind = drivers::DeviceKind::Camera;
    c.backend = "sim";
    c.params = {{"render", "test_pattern"},
                {"exposure_ms", 2},
                {"readout_ms", 3},
                {"trigger_to_exposure_ms", 0.05}};
    c.calibration = cal_;
    c.pool_frames = pool_frames;
    c.where = "conformance: sim camera";
    auto b = registry_.makeCamera(c);
    if (!b) return std::move(b).error();
    cam_ = std::make_unique<drivers::Camera>(c.id, c.backend, c.timing, std::move(b).value(),
                                             c.pool_frames);
    drivers::DeviceConfig t;
    t.id = "sim_trig";
    t.kind = drivers::DeviceKind::Trigger;
    t.backend = "sim";
    t.where = "conformance: sim trigger";
    auto tb = registry_.makeTrigger(t);
    if (!tb) return std::move(tb).error();
    trig_ =
        std::make_unique<drivers::TriggerOutput>(t.id, t.backend, t.timing, std::move(tb).value());
    if (Status st = trig_->open(); !st) return st;
    return cam_->open();
  }
  ~SimCameraUnderTest() override {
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
    t.pulse_interval_ns = 10 * kMillisecond;  // frame due 5.05 ms after a pulse
    t.frame_deadline_ns = 2 * kSecond;
    t.timestamp_before_ns = 0;
    t.timestamp_after_ns = 100 * kMicrosecond;  // exposure starts 50 us after the pulse, exactly
    t.stop_deadline_ns = 200 * kMillisecond;
    return t;
  }

 private:
  drivers::BackendRegistry registry_;
  std::shared_ptr<sim::World> world_;
  drivers::CameraCalibration cal_;
  std::unique_ptr<drivers::Camera> cam_;
  std::unique_ptr<drivers::TriggerOutput> trig_;
};

CameraFactory simFactory() {
  return {"sim", [](std::size_t pool_frames) -> Result<std::unique_ptr<CameraUnderTest>> {
            auto c = std::make_unique<SimCameraUnderTest>();
            if (Status st = c->build(pool_frames); !st) return std::move(st).error();
            return std::unique_ptr<CameraUnderTest>(std::move(c));
          }};
}

}  // namespace

INSTANTIATE_TEST_SUITE_P(Sim, CameraConformance, ::testing::Values(simFactory()), factoryName);

}  // namespace polarig::conformance
