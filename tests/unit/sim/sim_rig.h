// Test harness: a simulated rig built the way the daemon builds one (a
// BackendRegistry, DeviceConfigs, Rig::build), on a ManualClock, with a frame
// sink that collects frames. Thread-safety: thread-bound (one test thread).
#pragma once

#include <chrono>
#include <cmath>
#include <condition_variable>
#include <deque>
#include <map>
#include <string>
#include <thread>
#include <memory>
#include <mutex>
#include <optional>
#include <vector>

#include <gtest/gtest.h>
#include <opencv2/core.hpp>

#include "polarig/common/clock.h"
#include "polarig/drivers/registry.h"
#include "polarig/sim/backends.h"
#include "polarig/sim/world.h"

namespace polarig::sim::test {

// A dense LED sphere (Fibonacci lattice), as a light stage would have.
inline std::vector<Vec3> fibonacciLeds(int n) {
  std::vector<Vec3> out;
  const double golden = M_PI * (3.0 - std::sqrt(5.0));
  for (int i = 0; i < n; ++i) {
    const double y = 1.0 - 2.0 * (i + 0.5) / n;
    const double r = std::sqrt(1.0 - y * y);
    out.push_back({r * std::cos(golden * i), y, r * std::sin(golden * i)});
  }
  return out;
}

// A camera on the +z axis looking at the head, OpenCV convention.
inline drivers::CameraCalibration frontalCalibration(int width = 160, int height = 120,
                                                     double distance = 0.6) {
  drivers::CameraCalibration c;
  c.width = width;
  c.height = height;
  c.fx = c.fy = 1.6 * width;  // the head fills most of the frame height at 0.6 m
  c.cx = (width - 1) / 2.0;
  c.cy = (height - 1) / 2.0;
  c.rotation = {1, 0, 0, 0, -1, 0, 0, 0, -1};
  c.translation = {0, 0, distance};
  return c;
}

inline nlohmann::json noiselessParams() {
  return {{"read_noise_dn", 0}, {"electrons_per_dn", 0}};
}

constexpr TimeNs kSettle = 2 * kMillisecond;
constexpr TimeNs kSwitch = 20 * kMillisecond;

class SimRig {
 public:
  explicit SimRig(nlohmann::json camera_params = nlohmann::json::object(), int cameras = 1,
                  std::size_t pool_frames = 8, nlohmann::json light_params = nlohmann::json::object(),
                  nlohmann::json polarizer_params = nlohmann::json::object(),
                  nlohmann::json trigger_params = nlohmann::json::object(),
                  drivers::CameraCalibration cal = frontalCalibration())
      : clock(1 * kSecond), leds(fibonacciLeds(150)) {
    world = registerBackends(registry, clock, leds, {{"seed", 7}});
    std::vector<drivers::DeviceConfig> devices;
    for (int i = 0; i < cameras; ++i) {
      drivers::DeviceConfig c;
      c.id = "cam" + std::to_string(i);
      c.kind = drivers::DeviceKind::Camera;
      c.backend = "sim";
      c.params = camera_params;
      c.calibration = cal;
      c.pool_frames = pool_frames;
      c.where = "test: devices[" + std::to_string(i) + "]";
      devices.push_back(c);
    }
    auto add = [&](const char* id, drivers::DeviceKind kind, TimeNs latency, nlohmann::json p) {
      drivers::DeviceConfig c;
      c.id = id;
      c.kind = kind;
      c.backend = "sim";
      c.timing.latency_ns = latency;
      c.params = std::move(p);
      c.where = std::string("test: ") + id;
      devices.push_back(c);
    };
    add("light", drivers::DeviceKind::Light, kSettle, light_params);
    add("pol", drivers::DeviceKind::Polarizer, kSwitch, polarizer_params);
    add("trig", drivers::DeviceKind::Trigger, 0, trigger_params);
    // Built like Rig::build does, but keeping each back end's address so the
    // tests can read back-end counters directly.
    for (const auto& c : devices) {
      Status st = add_device(c);
      if (!st) {
        build_error = st.error().message;
        return;
      }
    }
    for (drivers::Device* d : all()) {
      Status st = d->open();
      if (!st) {
        build_error = st.error().message;
        return;
      }
    }
  }
  ~SimRig() {
    for (auto& c : cameras_) c->stop();
    for (drivers::Device* d : all()) d->close();
  }

  bool ok() const { return build_error.empty(); }
  drivers::Camera& cam(int i = 0) { return *cameras_.at(static_cast<std::size_t>(i)); }
  drivers::Light& light() { return *light_; }
  drivers::Polarizer& pol() { return *pol_; }
  drivers::TriggerOutput& trig() { return *trig_; }
  drivers::CameraModel model(int i = 0) { return cam(i).model(); }
  std::vector<drivers::Device*> all() {
    std::vector<drivers::Device*> out;
    for (auto& c : cameras_) out.push_back(c.get());
    if (light_) out.push_back(light_.get());
    if (pol_) out.push_back(pol_.get());
    if (trig_) out.push_back(trig_.get());
    return out;
  }
  // The wrapper's counters merged with the back end's.
  nlohmann::json counters(drivers::Device& d) {
    nlohmann::json j = d.counters().toJson();
    const nlohmann::json extra = backends_.at(d.id())->counters();
    for (const auto& [k, v] : extra.items()) j[k] = v;
    return j;
  }
  nlohmann::json info(drivers::Device& d) { return backends_.at(d.id())->info(); }

  // Delay from a pulse to the frame being due.
  TimeNs frameDelay(int i = 0) {
    const auto m = model(i);
    return m.trigger_to_exposure_ns + m.exposure_ns + m.readout_ns;
  }

  void startAll(const std::vector<Pattern>& patterns = {},
                std::optional<BoardSpec> board = std::nullopt) {
    drivers::TakeContext ctx;
    ctx.patterns = patterns;
    ctx.leds = leds;
    ctx.board = std::move(board);
    for (auto& c : cameras_) {
      ASSERT_TRUE(c->prepareTake(ctx).ok());
      ASSERT_TRUE(c->start([this](drivers::Frame&& f) {
                     std::lock_guard<std::mutex> g(mutex_);
                     frames_.push_back(std::move(f));
                     cv_.notify_all();
                   }).ok());
    }
  }

  // Waits (in real time) until `n` frames have arrived in total.
  bool waitFrames(std::size_t n, int ms = 5000) {
    std::unique_lock<std::mutex> lk(mutex_);
    return cv_.wait_for(lk, std::chrono::milliseconds(ms), [&] { return frames_.size() >= n; });
  }
  std::size_t frameCount() {
    std::lock_guard<std::mutex> g(mutex_);
    return frames_.size();
  }
  // Gives a moment for frames that should NOT arrive.
  void settleRealTime(int ms = 50) { std::this_thread::sleep_for(std::chrono::milliseconds(ms)); }

  std::vector<drivers::Frame> takeFrames() {
    std::lock_guard<std::mutex> g(mutex_);
    std::vector<drivers::Frame> out(std::make_move_iterator(frames_.begin()),
                                    std::make_move_iterator(frames_.end()));
    frames_.clear();
    return out;
  }

  // One shot as the sequencer would take it: light and polarizer, wait for
  // both, fire, advance through the exposure, collect one frame per camera.
  std::vector<drivers::Frame> shoot(const Pattern& p, Polarization pol_state) {
    EXPECT_TRUE(light().setPattern(p).ok());
    EXPECT_TRUE(pol().moveTo(pol_state).ok());
    clock.advance(kSwitch + kMillisecond);
    return fireAndCollect();
  }
  std::vector<drivers::Frame> fireAndCollect() {
    const std::size_t n = cameras_.size();
    EXPECT_TRUE(trig().fire().ok());
    clock.advance(frameDelay());
    EXPECT_TRUE(waitFrames(n)) << "frames did not arrive";
    auto frames = takeFrames();
    std::sort(frames.begin(), frames.end(),
              [](const drivers::Frame& a, const drivers::Frame& b) { return a.camera < b.camera; });
    return frames;
  }

  ManualClock clock;
  std::vector<Vec3> leds;
  drivers::BackendRegistry registry;
  std::shared_ptr<World> world;
  std::string build_error;

 private:
  Status add_device(const drivers::DeviceConfig& c) {
    switch (c.kind) {
      case drivers::DeviceKind::Camera: {
        auto b = registry.makeCamera(c);
        if (!b) return std::move(b).error();
        backends_[c.id] = b.value().get();
        cameras_.push_back(std::make_unique<drivers::Camera>(c.id, c.backend, c.timing,
                                                             std::move(b).value(), c.pool_frames));
        break;
      }
      case drivers::DeviceKind::Light: {
        auto b = registry.makeLight(c);
        if (!b) return std::move(b).error();
        backends_[c.id] = b.value().get();
        light_ = std::make_unique<drivers::Light>(c.id, c.backend, c.timing, std::move(b).value(), leds);
        break;
      }
      case drivers::DeviceKind::Polarizer: {
        auto b = registry.makePolarizer(c);
        if (!b) return std::move(b).error();
        backends_[c.id] = b.value().get();
        pol_ = std::make_unique<drivers::Polarizer>(c.id, c.backend, c.timing, std::move(b).value());
        break;
      }
      case drivers::DeviceKind::Trigger: {
        auto b = registry.makeTrigger(c);
        if (!b) return std::move(b).error();
        backends_[c.id] = b.value().get();
        trig_ = std::make_unique<drivers::TriggerOutput>(c.id, c.backend, c.timing, std::move(b).value());
        break;
      }
    }
    return {};
  }

  std::vector<std::unique_ptr<drivers::Camera>> cameras_;
  std::unique_ptr<drivers::Light> light_;
  std::unique_ptr<drivers::Polarizer> pol_;
  std::unique_ptr<drivers::TriggerOutput> trig_;
  std::map<std::string, drivers::BackendBase*> backends_;

  std::mutex mutex_;
  std::condition_variable cv_;
  std::deque<drivers::Frame> frames_;
};

// A frame's pixels as float (a copy).
inline cv::Mat toFloat(const drivers::Frame& f) {
  cv::Mat m(f.height, f.width, CV_16UC1, const_cast<std::uint8_t*>(f.pixels.data()));
  cv::Mat out;
  m.convertTo(out, CV_32F);
  return out;
}

}  // namespace polarig::sim::test
