// Camera role: exposes on each trigger pulse and delivers frames from a fixed
// buffer pool to a sink. Thread-safety: thread-safe; the sink is called from
// the back end's own acquisition thread.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "polarig/common/pattern.h"
#include "polarig/drivers/buffer_pool.h"
#include "polarig/drivers/device.h"

namespace polarig::drivers {

// Intrinsics, lens distortion and extrinsics, from the rig config. Extrinsics
// map rig to camera frame: X_cam = R * X_rig + t (OpenCV camera convention).
struct CameraCalibration {
  int width = 0;
  int height = 0;
  double fx = 0, fy = 0, cx = 0, cy = 0;
  // OpenCV's model and order: k1, k2, p1, p2, k3 (all 0: no distortion).
  std::array<double, 5> distortion{0, 0, 0, 0, 0};
  std::array<double, 9> rotation{1, 0, 0, 0, 1, 0, 0, 0, 1};  // row-major
  std::array<double, 3> translation{0, 0, 0};
};

// What a camera is and how it times an exposure.
struct CameraModel {
  std::string pixel_format = "Mono16";
  int bit_depth = 12;
  int black_level = 0;
  CameraCalibration calibration;
  TimeNs trigger_to_exposure_ns = 0;  // pulse to start of exposure
  // How much later than that an exposure may start (a camera that services
  // software triggers on a poll, e.g. every 40 ms). The planner adds it to the
  // shot spacing and the frame window, like a trigger's latency_ms.
  TimeNs trigger_jitter_ns = 0;
  TimeNs exposure_ns = 5 * kMillisecond;
  TimeNs readout_ns = 10 * kMillisecond;  // end of exposure to frame in host memory

  std::size_t frameBytes() const {
    return static_cast<std::size_t>(calibration.width) * calibration.height * 2;
  }
};

enum class FrameStatus { Ok, Corrupt };

// One exposure. Pixels are uint16 in host byte order, row-major, mono,
// `width * height` of them, holding linear sensor values of `bit_depth` bits.
struct Frame {
  std::string camera;
  std::uint64_t sequence = 0;       // per camera, counts every exposure
  TimeNs timestamp_ns = 0;          // start of exposure, host monotonic clock
  TimeNs delivered_ns = 0;          // when the frame reached the host
  int width = 0;
  int height = 0;
  int bit_depth = 0;
  FrameStatus status = FrameStatus::Ok;
  PooledBuffer pixels;
};

using FrameSink = std::function<void(Frame&&)>;

// What a take needs cameras to know beforehand (so a simulated camera can
// precompute its renderings outside the timed burst).
struct TakeContext {
  std::vector<Pattern> patterns;
  std::vector<Vec3> leds;
  // A calibration take's board (the protocol's); a simulated camera then
  // renders the board through its pose list instead of the head.
  std::optional<BoardSpec> board;
};

// A file a back end wants stored with the take (a sim camera's ground truth).
struct Attachment {
  std::string relative_path;  // e.g. "truth/cam0/normal.exr"
  std::string bytes;
};

class CameraBackend : public BackendBase {
 public:
  virtual CameraModel model() const = 0;
  virtual Status prepareTake(const TakeContext&) { return {}; }
  // Starts triggered acquisition: one frame per trigger pulse, into `pool`.
  // A frame with no free buffer is dropped and counted, never waited for.
  virtual Status start(FrameSink sink, std::shared_ptr<BufferPool> pool) = 0;
  virtual void stop() = 0;
  virtual std::vector<Attachment> takeAttachments() { return {}; }
};

class Camera final : public Device {
 public:
  Camera(std::string id, std::string backend_name, DeviceTiming timing,
         std::unique_ptr<CameraBackend> backend, std::size_t pool_frames);

  CameraModel model() const;
  Status prepareTake(const TakeContext& ctx);
  Status start(FrameSink sink);
  void stop();
  std::vector<Attachment> takeAttachments();
  const std::shared_ptr<BufferPool>& pool() const { return pool_; }

 protected:
  BackendBase& backendBase() override { return *backend_; }
  const BackendBase& backendBase() const override { return *backend_; }

 private:
  std::unique_ptr<CameraBackend> backend_;
  std::size_t pool_frames_;
  std::shared_ptr<BufferPool> pool_;
};

}  // namespace polarig::drivers
