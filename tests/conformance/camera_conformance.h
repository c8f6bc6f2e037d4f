// Camera conformance suite: the same checks run over every camera back end.
//
// A back end takes part by writing one .cpp file in this folder that builds a
// CameraFactory and instantiates the suite with it:
//
//   #include "camera_conformance.h"
//   namespace polarig::conformance {
//   CameraFactory myFactory() { ... }
//   INSTANTIATE_TEST_SUITE_P(Mine, CameraConformance, ::testing::Values(myFactory()),
//                            factoryName);
//   }
//
// The checks (camera_conformance.cpp) are described in docs/backends/conformance.md.
//
// Interface contract (stable; change only with every instantiation's owner):
//  - CameraFactory::make(pool_frames) builds ONE camera through the real
//    drivers::BackendRegistry (the back end's own register*Backends function)
//    and a drivers::Camera wrapper holding `pool_frames` pool buffers, with a
//    calibration of its choosing, and open()s it. It returns the camera in
//    state Ok, not started; the suite calls camera().start(sink) itself.
//    Everything the camera needs (a simulated world, a fake GigE camera, a
//    mocked V4L2 seam, a trigger output) lives inside the CameraUnderTest and
//    dies with it.
//  - CameraUnderTest::deliverPulses(n) sends n trigger pulses the way the rig
//    would (sim: the sim trigger's fire(); GigE: a software trigger; UVC: the
//    software-capture pulse bus), spaced by timing().pulse_interval_ns so that
//    each pulse can yield its own frame, and returns each pulse's host
//    monotonic time (CLOCK_MONOTONIC, as fire() returns it). It returns
//    without waiting for the frames.
//  - Time is real (SteadyClock) for every back end, so deadlines mean the same.
//  - Back ends count a frame lost for want of a pool buffer in their counters
//    as "frames_dropped_no_buffer" (the sim camera's name), visible in
//    Camera::describe()["counters"].
// Thread-safety: thread-bound (one test thread); the frame sink runs on the
// back end's acquisition thread.
#pragma once

#include <gtest/gtest.h>

#include <chrono>
#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "polarig/common/clock.h"
#include "polarig/common/result.h"
#include "polarig/drivers/camera.h"

namespace polarig::conformance {

// How a camera under test is timed; all real time.
struct ConformanceTiming {
  TimeNs pulse_interval_ns = 50 * kMillisecond;  // deliverPulses spaces pulses by this
  TimeNs frame_deadline_ns = 2 * kSecond;        // pulse to frame in hand, worst case
  // A frame's timestamp_ns must lie in [pulse - before, pulse + after].
  TimeNs timestamp_before_ns = 0;
  TimeNs timestamp_after_ns = 20 * kMillisecond;
  TimeNs stop_deadline_ns = 500 * kMillisecond;  // stop() must return within this
};

// One built, opened camera and whatever it needs to run.
class CameraUnderTest {
 public:
  virtual ~CameraUnderTest() = default;
  virtual drivers::Camera& camera() = 0;
  // The calibration the camera was configured with (model() must match it).
  virtual drivers::CameraCalibration calibration() const = 0;
  // Sends n pulses (see the contract above); the pulse times, in order.
  virtual Result<std::vector<TimeNs>> deliverPulses(int n) = 0;
  virtual ConformanceTiming timing() const = 0;
};

struct CameraFactory {
  std::string name;  // [A-Za-z0-9_], names the instantiation's tests
  std::function<Result<std::unique_ptr<CameraUnderTest>>(std::size_t pool_frames)> make;
};

inline std::ostream& operator<<(std::ostream& os, const CameraFactory& f) { return os << f.name; }

// Name generator for INSTANTIATE_TEST_SUITE_P.
inline std::string factoryName(const ::testing::TestParamInfo<CameraFactory>& info) {
  return info.param.name;
}

// A sink that keeps every frame (holding its pool buffer) until taken, and
// notes any frame arriving after markStopped(). Thread-safety: thread-safe.
class FrameCollector {
 public:
  drivers::FrameSink sink() {
    return [this](drivers::Frame&& f) {
      std::lock_guard<std::mutex> g(mutex_);
      if (stopped_) ++after_stop_;
      frames_.push_back(std::move(f));
      cv_.notify_all();
    };
  }
  // Waits until at least n frames are held, at most `deadline_ns` of real time.
  bool waitFor(std::size_t n, TimeNs deadline_ns) {
    std::unique_lock<std::mutex> lk(mutex_);
    return cv_.wait_for(lk, std::chrono::nanoseconds(deadline_ns),
                        [&] { return frames_.size() >= n; });
  }
  std::size_t count() {
    std::lock_guard<std::mutex> g(mutex_);
    return frames_.size();
  }
  std::vector<drivers::Frame> take() {
    std::lock_guard<std::mutex> g(mutex_);
    std::vector<drivers::Frame> out = std::move(frames_);
    frames_.clear();
    return out;
  }
  void markStopped() {
    std::lock_guard<std::mutex> g(mutex_);
    stopped_ = true;
  }
  std::size_t framesAfterStop() {
    std::lock_guard<std::mutex> g(mutex_);
    return after_stop_;
  }

 private:
  std::mutex mutex_;
  std::condition_variable cv_;
  std::vector<drivers::Frame> frames_;
  bool stopped_ = false;
  std::size_t after_stop_ = 0;
};

// The suite; its TESTs are in camera_conformance.cpp.
class CameraConformance : public ::testing::TestWithParam<CameraFactory> {
 protected:
  // Builds the camera with `pool_frames` buffers; fails the test on error.
  std::unique_ptr<CameraUnderTest> build(std::size_t pool_frames = 8);
};

}  // namespace polarig::conformance
