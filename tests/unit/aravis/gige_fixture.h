// Test harness: a sim World on the real clock, sim/gige fake GigE cameras on
// loopback addresses, and aravis camera back ends built through the registry
// the way the daemon builds them. Thread-safety: thread-bound (test thread).
#pragma once

#include <chrono>
#include <condition_variable>
#include <deque>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "../sim/sim_rig.h"
#include "polarig/drivers/aravis/backends.h"
#include "polarig/sim/devices.h"
#include "polarig/sim/gige/fake_gige_camera.h"

namespace polarig::aravistest {

using sim::test::fibonacciLeds;
using sim::test::frontalCalibration;

// Collects frames from any number of cameras.
class FrameCollector {
 public:
  drivers::FrameSink sink() {
    return [this](drivers::Frame&& f) {
      std::lock_guard<std::mutex> g(mutex_);
      frames_.push_back(std::move(f));
      cv_.notify_all();
    };
  }
  bool waitFor(std::size_t n, int ms = 3000) {
    std::unique_lock<std::mutex> lk(mutex_);
    return cv_.wait_for(lk, std::chrono::milliseconds(ms), [&] { return frames_.size() >= n; });
  }
  std::size_t size() {
    std::lock_guard<std::mutex> g(mutex_);
    return frames_.size();
  }
  std::vector<drivers::Frame> take() {
    std::lock_guard<std::mutex> g(mutex_);
    std::vector<drivers::Frame> out(std::make_move_iterator(frames_.begin()), std::make_move_iterator(frames_.end()));
    frames_.clear();
    return out;
  }

 private:
  std::mutex mutex_;
  std::condition_variable cv_;
  std::deque<drivers::Frame> frames_;
};

// Sim camera params shared by the fake and by any reference sim camera, so
// that both render the same pixels for the same pulse.
inline nlohmann::json simCameraParams() {
  return {{"exposure_ms", 5}, {"readout_ms", 4}, {"bit_depth", 12}, {"seed", 42}};
}

inline drivers::DeviceConfig simCameraConfig(const std::string& id, nlohmann::json params = simCameraParams(),
                                             drivers::CameraCalibration cal = frontalCalibration()) {
  drivers::DeviceConfig c;
  c.id = id;
  c.kind = drivers::DeviceKind::Camera;
  c.backend = "sim";
  c.params = std::move(params);
  c.calibration = cal;
  c.where = "test: " + id;
  return c;
}

inline nlohmann::json aravisParams(const std::string& address, const std::string& trigger = "line") {
  return {{"device", address},   {"trigger", trigger},        {"pixel_format", "Mono16"}, {"bit_depth", 12},
          {"exposure_ms", 5},    {"readout_ms", 4},           {"trigger_to_exposure_ms", 0.05},
          {"packet_size", 9000}, {"timestamp", "host_realtime"}, {"watchdog_ms", 100}};
}

inline drivers::DeviceConfig aravisConfig(const std::string& id, nlohmann::json params,
                                          drivers::CameraCalibration cal = frontalCalibration()) {
  drivers::DeviceConfig c;
  c.id = id;
  c.kind = drivers::DeviceKind::Camera;
  c.backend = "aravis";
  c.params = std::move(params);
  c.calibration = cal;
  c.pool_frames = 8;
  c.where = "test: devices[" + id + "]";
  return c;
}

// One sim world (real clock) with its light, polarizer and trigger back ends.
struct SimWorld {
  SimWorld() : leds(fibonacciLeds(150)) {
    world = std::make_shared<sim::World>(SteadyClock::instance(), leds, nlohmann::json{{"seed", 7}});
    auto cfg = [](const char* id, drivers::DeviceKind k, TimeNs latency) {
      drivers::DeviceConfig c;
      c.id = id;
      c.kind = k;
      c.backend = "sim";
      c.timing.latency_ns = latency;
      c.where = std::string("test: ") + id;
      return c;
    };
    light = std::move(sim::makeSimLight(world, cfg("light", drivers::DeviceKind::Light, 2 * kMillisecond))).value();
    pol = std::move(sim::makeSimPolarizer(world, cfg("pol", drivers::DeviceKind::Polarizer, 20 * kMillisecond)))
              .value();
    trig = std::move(sim::makeSimTrigger(world, cfg("trig", drivers::DeviceKind::Trigger, 0))).value();
    EXPECT_TRUE(light->open().ok());
    EXPECT_TRUE(pol->open().ok());
    EXPECT_TRUE(trig->open().ok());
  }
  ~SimWorld() {
    trig->close();
    pol->close();
    light->close();
  }
  std::vector<Vec3> leds;
  std::shared_ptr<sim::World> world;
  std::unique_ptr<drivers::LightBackend> light;
  std::unique_ptr<drivers::PolarizerBackend> pol;
  std::unique_ptr<drivers::TriggerBackend> trig;
};

inline std::unique_ptr<sim::gige::FakeGigeCamera> makeFake(SimWorld& w, const std::string& address,
                                                           const std::string& serial,
                                                           nlohmann::json params = simCameraParams(),
                                                           double lost_ratio = 0) {
  sim::gige::FakeGigeOptions o;
  o.address = address;
  o.serial = serial;
  o.camera = simCameraConfig("fake-" + serial, std::move(params));
  o.lost_packet_ratio = lost_ratio;
  auto r = sim::gige::FakeGigeCamera::create(w.world, o);
  EXPECT_TRUE(r.ok()) << (r.ok() ? "" : r.error().message);
  if (!r.ok()) return nullptr;
  return std::move(r).value();
}

// An aravis camera wrapped like the daemon wraps it, with its back end kept
// for direct counters/info reads.
struct AravisCam {
  std::unique_ptr<drivers::Camera> cam;
  drivers::CameraBackend* backend = nullptr;
  std::string error;
};

inline AravisCam makeAravisCamera(const drivers::BackendRegistry& reg, const drivers::DeviceConfig& c) {
  AravisCam out;
  auto b = reg.makeCamera(c);
  if (!b) {
    out.error = b.error().message;
    return out;
  }
  out.backend = b.value().get();
  drivers::DeviceTiming t;
  t.latency_ns = 50 * kMicrosecond;
  out.cam = std::make_unique<drivers::Camera>(c.id, "aravis", t, std::move(b).value(), c.pool_frames);
  return out;
}

inline std::uint64_t counter(const nlohmann::json& j, const std::string& k) {
  return j.contains(k) ? j.at(k).get<std::uint64_t>() : 0;
}

}  // namespace polarig::aravistest
