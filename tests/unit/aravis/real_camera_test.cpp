// Against a real GigE Vision / USB3 Vision camera, when one is attached:
// POLARIG_ARAVIS_REAL_CAMERA=<Aravis device id or IPv4 address> and
// POLARIG_ARAVIS_REAL_REGION=<W>x<H> (a region the sensor supports). Without
// them it lists what discovery finds and exits 77 (CTest skip), saying why.
// Checks: open with range checks on and read-back verification, software
// trigger, frames within a deadline, timestamps increasing and near the
// trigger on the host clock, the timestamp source in info().
#include <arv.h>

#include <cstdio>
#include <cstdlib>
#include <string>
#include <thread>

#include "gige_fixture.h"
#include "polarig/drivers/aravis/camera.h"

namespace {

std::string g_device;
int g_width = 0, g_height = 0;

TEST(RealCamera, SoftwareTriggeredFramesOnTheHostClock) {
  using namespace polarig;
  drivers::BackendRegistry reg;
  drivers::registerAravisBackends(reg);
  drivers::CameraCalibration cal = aravistest::frontalCalibration(g_width, g_height);
  nlohmann::json p = {{"device", g_device}, {"trigger", "software"}, {"pixel_format", "Mono8"}, {"exposure_ms", 2}};
  aravistest::AravisCam a = aravistest::makeAravisCamera(reg, aravistest::aravisConfig("real0", p, cal));
  ASSERT_TRUE(a.cam) << a.error;
  const Status st = a.cam->open();
  ASSERT_TRUE(st.ok()) << st.error().message;
  std::printf("info: %s\n", a.backend->info().dump().c_str());
  aravistest::FrameCollector frames;
  ASSERT_TRUE(a.cam->start(frames.sink()).ok());
  auto* arv = dynamic_cast<drivers::aravis::AravisCamera*>(a.backend);
  TimeNs last = 0;
  for (int i = 0; i < 5; ++i) {
    auto t = arv->softwareTrigger();
    ASSERT_TRUE(t.ok()) << t.error().message;
    ASSERT_TRUE(frames.waitFor(1, 2000)) << "no frame within 2 s of trigger " << i;
    auto f = frames.take();
    EXPECT_EQ(f[0].status, drivers::FrameStatus::Ok);
    EXPECT_GT(f[0].timestamp_ns, last);
    EXPECT_LT(std::llabs(f[0].timestamp_ns - t.value()), 50 * kMillisecond) << "timestamp far from the trigger";
    std::printf("trigger %d: frame in hand after %.2f ms, timestamp - trigger %.3f ms\n", i,
                nsToMs(f[0].delivered_ns - t.value()), nsToMs(f[0].timestamp_ns - t.value()));
    last = f[0].timestamp_ns;
  }
  a.cam->stop();
  std::printf("counters: %s\n", a.cam->describe().at("counters").dump().c_str());
  a.cam->close();
}

}  // namespace

int main(int argc, char** argv) {
  const char* dev = std::getenv("POLARIG_ARAVIS_REAL_CAMERA");
  const char* region = std::getenv("POLARIG_ARAVIS_REAL_REGION");
  if (!dev || !region || std::sscanf(region, "%dx%d", &g_width, &g_height) != 2) {
    arv_update_device_list();
    std::string found;
    for (unsigned i = 0; i < arv_get_n_devices(); ++i) {
      const std::string id = arv_get_device_id(i);
      if (id.rfind("Aravis-Fake", 0) != 0) found += " " + id;
    }
    std::printf("SKIP: no real camera configured (set POLARIG_ARAVIS_REAL_CAMERA and POLARIG_ARAVIS_REAL_REGION=WxH); "
                "real cameras discovered:%s\n",
                found.empty() ? " none" : found.c_str());
    return 77;
  }
  g_device = dev;
  ::testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
