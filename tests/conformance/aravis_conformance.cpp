// The aravis camera back end in the conformance suite, against a sim/gige
// fake GigE Vision camera on 127.0.0.1 (the host's only loopback address that
// Aravis will bind a fake camera to; the suite's RESOURCE_LOCK serialises it).
// Pulses go the way a rig with a hardware trigger line sends them: the sim
// trigger's fire() puts the pulse on the World bus, the fake renders it and
// emits it over GVSP, the aravis camera (TriggerSource Line0) receives it.
// Timestamps come from the fake's exposure-start stamp ("host_realtime").
#include <thread>

#include "camera_conformance.h"
#include "polarig/drivers/aravis/backends.h"
#include "polarig/drivers/registry.h"
#include "polarig/sim/backends.h"
#include "polarig/sim/gige/fake_gige_camera.h"

namespace polarig::conformance {
namespace {

constexpr const char* kAddress = "127.0.0.1";

class AravisCameraUnderTest final : public CameraUnderTest {
 public:
  Status build(std::size_t pool_frames) {
    world_ = sim::registerBackends(registry_, SteadyClock::instance(), {{0, 0, 1}, {0, 1, 0}},
                                   {{"seed", 1}});
    drivers::registerAravisBackends(registry_);
    cal_.width = 160;
    cal_.height = 120;
    cal_.fx = cal_.fy = 256;
    cal_.cx = 79.5;
    cal_.cy = 59.5;

    sim::gige::FakeGigeOptions o;
    o.address = kAddress;
    o.serial = "CONF1";
    o.camera.id = "gige_sim";
    o.camera.kind = drivers::DeviceKind::Camera;
    o.camera.backend = "sim";
    o.camera.params = {{"render", "test_pattern"},
                       {"exposure_ms", 2},
                       {"readout_ms", 3},
                       {"trigger_to_exposure_ms", 0.05},
                       {"bit_depth", 12}};
    o.camera.calibration = cal_;
    o.camera.where = "conformance: sim/gige camera";
    // ArvGvFakeCamera sends the first frame after AcquisitionStart only on
    // its 100 ms idle poll tick, so a whole pulse train (at most 6 pulses,
    // 100 ms: PulsesGiveFramesInOrderNearThePulse) can be rendered before
    // any frame leaves. The default 4 (+1 in flight) dropped the 6th frame.
    o.queue_frames = 6;
    auto fake = sim::gige::FakeGigeCamera::create(world_, o);
    if (!fake) return std::move(fake).error();
    fake_ = std::move(fake).value();

    drivers::DeviceConfig c;
    c.id = "aravis_cam";
    c.kind = drivers::DeviceKind::Camera;
    c.backend = "aravis";
    c.params = {{"device", kAddress},
                {"trigger", "line"},
                {"pixel_format", "Mono16"},
                {"bit_depth", 12},
                {"exposure_ms", 2},
                {"readout_ms", 3},
                {"trigger_to_exposure_ms", 0.05},
                {"packet_size", 9000},
                {"timestamp", "host_realtime"}};
    c.calibration = cal_;
    c.pool_frames = pool_frames;
    c.where = "conformance: aravis camera";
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
  ~AravisCameraUnderTest() override {
    if (cam_) {
      cam_->stop();
      cam_->close();
    }
    if (trig_) trig_->close();
    fake_.reset();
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
    t.pulse_interval_ns =
        20 * kMillisecond;  // the sim is busy 5.05 ms; the fake emits one frame at a time
    t.frame_deadline_ns =
        2 * kSecond;  // the fake's first frame after AcquisitionStart: up to 100 ms
    t.timestamp_before_ns = 0;
    t.timestamp_after_ns =
        500 * kMicrosecond;  // exposure starts 50 us after the pulse; clock-read jitter
    t.stop_deadline_ns = 500 * kMillisecond;
    return t;
  }

 private:
  drivers::BackendRegistry registry_;
  std::shared_ptr<sim::World> world_;
  drivers::CameraCalibration cal_;
  std::unique_ptr<sim::gige::FakeGigeCamera> fake_;
  std::unique_ptr<drivers::Camera> cam_;
  std::unique_ptr<drivers::TriggerOutput> trig_;
};

CameraFactory aravisFactory() {
  return {"aravis", [](std::size_t pool_frames) -> Result<std::unique_ptr<CameraUnderTest>> {
            auto c = std::make_unique<AravisCameraUnderTest>();
            if (Status st = c->build(pool_frames); !st) return std::move(st).error();
            return std::unique_ptr<CameraUnderTest>(std::move(c));
          }};
}

}  // namespace

INSTANTIATE_TEST_SUITE_P(Aravis, CameraConformance, ::testing::Values(aravisFactory()),
                         factoryName);

}  // namespace polarig::conformance
