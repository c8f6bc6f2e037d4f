// Test harness: a "v4l2" camera built the way the daemon builds one (the
// BackendRegistry filled by registerV4l2Backends, a DeviceConfig, the
// drivers::Camera wrapper) over a mocked UVC camera, with the
// "v4l2_software" trigger on a private pulse bus and a collecting sink.
// Thread-safety: thread-bound (one test thread).
#pragma once

#include <gtest/gtest.h>

#include <chrono>
#include <condition_variable>
#include <deque>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "polarig/drivers/registry.h"
#include "polarig/drivers/v4l2/backends.h"
#include "polarig/drivers/v4l2/mock_uvc.h"

namespace polarig::drivers::v4l2::test {

inline const char* kDev = "/dev/video0";

inline CameraCalibration calibration(int w = 160, int h = 120) {
  CameraCalibration c;
  c.width = w;
  c.height = h;
  c.fx = c.fy = 200;
  c.cx = (w - 1) / 2.0;
  c.cy = (h - 1) / 2.0;
  return c;
}

// 100 fps (10 ms frames), 2 ms manual exposure, GREY 160x120.
inline nlohmann::json baseParams() {
  // 16 buffers: this shared 2-core VM stalls a thread for up to ~100 ms now
  // and then (measured); the driver drops frames only when every buffer is
  // filled before the acquisition thread runs again (frames_dropped_driver).
  return {{"device", kDev},      {"pixel_format", "GREY"},  {"fps", 100},
          {"exposure_us", 2000}, {"frame_timeout_ms", 500}, {"buffers", 16}};
}

class V4l2Rig {
 public:
  explicit V4l2Rig(mock::MockUvcSpec spec = {}) : io(std::make_shared<mock::MockUvcIo>()) {
    io->addDevice(kDev, std::move(spec));
    registerV4l2Backends(registry, V4l2Options{io, &bus});
  }
  ~V4l2Rig() {
    if (cam) {
      cam->stop();
      cam->close();
    }
    if (trig) trig->close();
  }

  // Builds camera and trigger; the camera is not opened.
  Status build(nlohmann::json params = baseParams(), CameraCalibration cal = calibration(),
               std::size_t pool_frames = 8) {
    DeviceConfig c;
    c.id = "uvc0";
    c.kind = DeviceKind::Camera;
    c.backend = "v4l2";
    c.params = std::move(params);
    c.calibration = cal;
    c.pool_frames = pool_frames;
    c.where = "test: devices[0]";
    auto b = registry.makeCamera(c);
    if (!b) return std::move(b).error();
    backend = b.value().get();
    cam = std::make_unique<Camera>(c.id, c.backend, c.timing, std::move(b).value(), c.pool_frames);
    DeviceConfig t;
    t.id = "trig";
    t.kind = DeviceKind::Trigger;
    t.backend = "v4l2_software";
    t.where = "test: devices[1]";
    auto tb = registry.makeTrigger(t);
    if (!tb) return std::move(tb).error();
    trig = std::make_unique<TriggerOutput>(t.id, t.backend, t.timing, std::move(tb).value());
    return trig->open();
  }
  Status buildAndOpen(nlohmann::json params = baseParams(), CameraCalibration cal = calibration(),
                      std::size_t pool_frames = 8) {
    if (Status st = build(std::move(params), cal, pool_frames); !st) return st;
    return cam->open();
  }

  Status start() {
    return cam->start([this](Frame&& f) {
      std::lock_guard<std::mutex> g(mutex_);
      frames_.push_back(std::move(f));
      cv_.notify_all();
    });
  }

  // Fires n pulses `gap` apart; returns their times.
  std::vector<TimeNs> pulses(int n, TimeNs gap = 30 * kMillisecond) {
    std::vector<TimeNs> out;
    for (int i = 0; i < n; ++i) {
      if (i > 0) std::this_thread::sleep_for(std::chrono::nanoseconds(gap));
      auto r = trig->fire();
      EXPECT_TRUE(r.ok());
      if (r) out.push_back(r.value());
    }
    return out;
  }

  // Says, when it fails, what the camera counted (the why of a missing frame).
  ::testing::AssertionResult waitFrames(std::size_t n, int ms = 2000) {
    std::size_t have = 0;
    {
      std::unique_lock<std::mutex> lk(mutex_);
      if (cv_.wait_for(lk, std::chrono::milliseconds(ms), [&] { return frames_.size() >= n; }))
        return ::testing::AssertionSuccess();
      have = frames_.size();
    }
    return ::testing::AssertionFailure() << "got " << have << " of " << n << " frames; counters "
                                         << cam->describe()["counters"].dump();
  }
  std::size_t frameCount() {
    std::lock_guard<std::mutex> g(mutex_);
    return frames_.size();
  }
  std::vector<Frame> takeFrames() {
    std::lock_guard<std::mutex> g(mutex_);
    std::vector<Frame> out(std::make_move_iterator(frames_.begin()),
                           std::make_move_iterator(frames_.end()));
    frames_.clear();
    return out;
  }

  // Wrapper and back-end counters, as devices.list shows them.
  std::uint64_t counter(const std::string& name) {
    const auto c = cam->describe()["counters"];
    return c.contains(name) ? c[name].get<std::uint64_t>() : 0;
  }
  // Polls a counter until it reaches `value` (2 s at most).
  bool waitCounter(const std::string& name, std::uint64_t value) {
    for (int i = 0; i < 1000; ++i) {
      if (counter(name) >= value) return true;
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
    }
    return false;
  }

  std::shared_ptr<mock::MockUvcIo> io;
  PulseBus bus;
  BackendRegistry registry;
  CameraBackend* backend = nullptr;
  std::unique_ptr<Camera> cam;
  std::unique_ptr<TriggerOutput> trig;

 private:
  std::mutex mutex_;
  std::condition_variable cv_;
  std::deque<Frame> frames_;
};

}  // namespace polarig::drivers::v4l2::test
