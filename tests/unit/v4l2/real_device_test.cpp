// The "v4l2" back end on a real camera, wherever one is plugged in: opens the
// first usable capture node (or $POLARIG_V4L2_DEVICE) through the real kernel,
// streams, fires software pulses and checks frames and timestamps.
// Exits 77 (CTest SKIP) with the reason when there is no usable device.
// Env: POLARIG_V4L2_DEVICE, POLARIG_V4L2_FORMAT (GREY|Y16 |YUYV, default the
// first of those offered), POLARIG_V4L2_WIDTH/HEIGHT/FPS (default the first
// discrete size, 30 fps).
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "polarig/drivers/registry.h"
#include "polarig/drivers/v4l2/backends.h"

using namespace polarig;
using namespace polarig::drivers;

namespace {

constexpr int kSkip = 77;

std::string env(const char* k, const std::string& fallback = "") {
  const char* v = std::getenv(k);
  return v ? std::string(v) : fallback;
}

int fail(const std::string& why) {
  std::fprintf(stderr, "FAIL: %s\n", why.c_str());
  return 1;
}

}  // namespace

int main() {
  const nlohmann::json probe = probeV4l2();
  const std::string wanted = env("POLARIG_V4L2_DEVICE");
  nlohmann::json dev;
  for (const auto& d : probe)
    if ((wanted.empty() || d["path"] == wanted) && d.value("usable", false)) {
      dev = d;
      break;
    }
  if (dev.is_null()) {
    std::printf(
        "SKIP: no usable V4L2 capture device (%zu /dev/video* nodes found%s); this test needs a "
        "UVC "
        "camera plugged in\n",
        probe.size(), wanted.empty() ? "" : (", none of them " + wanted).c_str());
    return kSkip;
  }
  std::string fourcc = env("POLARIG_V4L2_FORMAT");
  int w = std::atoi(env("POLARIG_V4L2_WIDTH", "0").c_str());
  int h = std::atoi(env("POLARIG_V4L2_HEIGHT", "0").c_str());
  for (const auto& f : dev["formats"]) {
    const std::string fc = f["fourcc"];
    if (!fourcc.empty() && fc != fourcc) continue;
    if (fourcc.empty() && fc != "GREY" && fc != "Y16 " && fc != "YUYV") continue;
    fourcc = fc;
    if ((w == 0 || h == 0) && !f["sizes"].empty() && f["sizes"][0].is_array()) {
      w = f["sizes"][0][0];
      h = f["sizes"][0][1];
    }
    break;
  }
  if (fourcc.empty() || w == 0 || h == 0) {
    std::printf(
        "SKIP: %s offers none of GREY, Y16, YUYV with a discrete size (set "
        "POLARIG_V4L2_FORMAT/WIDTH/HEIGHT)\n",
        dev["path"].get<std::string>().c_str());
    return kSkip;
  }
  const double fps = std::atof(env("POLARIG_V4L2_FPS", "30").c_str());
  std::printf("camera %s (%s, %s): %s %dx%d at %g fps\n", dev["path"].get<std::string>().c_str(),
              dev["card"].get<std::string>().c_str(), dev["bus"].get<std::string>().c_str(),
              fourcc.c_str(), w, h, fps);

  BackendRegistry registry;
  v4l2::PulseBus bus;
  registerV4l2Backends(registry, v4l2::V4l2Options{nullptr, &bus});
  DeviceConfig c;
  c.id = "uvc";
  c.kind = DeviceKind::Camera;
  c.backend = "v4l2";
  c.params = {{"device", dev["path"]}, {"pixel_format", fourcc}, {"fps", fps}};
  c.calibration.width = w;
  c.calibration.height = h;
  c.calibration.fx = c.calibration.fy = w;
  c.where = "real_device_test";
  auto b = registry.makeCamera(c);
  if (!b) return fail(b.error().message);
  Camera cam(c.id, c.backend, c.timing, std::move(b).value(), 8);
  if (Status st = cam.open(); !st) return fail(st.error().message);
  std::mutex m;
  std::condition_variable cv;
  std::vector<Frame> frames;
  if (Status st = cam.start([&](Frame&& f) {
        std::lock_guard<std::mutex> g(m);
        frames.push_back(std::move(f));
        cv.notify_all();
      });
      !st)
    return fail(st.error().message);
  const TimeNs period = static_cast<TimeNs>(1e9 / fps);
  std::vector<TimeNs> pulses;
  std::this_thread::sleep_for(std::chrono::milliseconds(500));  // cameras take a moment to start
  for (int i = 0; i < 5; ++i) {
    pulses.push_back(SteadyClock::instance().now());
    bus.publish(pulses.back());
    std::this_thread::sleep_for(std::chrono::nanoseconds(3 * period));
  }
  {
    std::unique_lock<std::mutex> lk(m);
    cv.wait_for(lk, std::chrono::seconds(3), [&] { return frames.size() >= 5; });
  }
  cam.stop();
  std::printf("%s\n", cam.describe().dump(2).c_str());
  if (frames.size() != 5) return fail("got " + std::to_string(frames.size()) + " of 5 frames");
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const Frame& f = frames[i];
    const double dt = nsToMs(f.timestamp_ns - pulses[i]);
    std::printf("frame %zu: sequence %llu, exposure start - pulse = %.2f ms\n", i,
                static_cast<unsigned long long>(f.sequence), dt);
    if (f.width != w || f.height != h) return fail("wrong frame size");
    if (f.timestamp_ns < pulses[i] - 2 * period || f.timestamp_ns > pulses[i] + 3 * period)
      return fail("timestamp not near its pulse");
    if (i > 0 && f.sequence <= frames[i - 1].sequence) return fail("sequence not increasing");
  }
  cam.close();
  std::printf("PASS\n");
  return 0;
}
