// A simulated GigE Vision camera: Aravis's in-process fake GV camera
// (arv_gv_fake_camera_new) on one loopback address, speaking real GVCP/GVSP,
// whose pixels are the simulator's. It owns a sim camera back end
// (sim::makeSimCamera) that listens to the World's trigger bus like any sim
// camera: a World pulse makes it render under the physical light/polarizer
// state at exposure, and the rendered frame is then emitted by the fake GV
// camera, as a hardware trigger line would have made a real camera emit it.
//
// Emission: the rendered frame goes into a bounded hand-off queue; an emitter
// thread pokes the fake camera's software-trigger register (temporarily
// switching a Line trigger source to Software, restored as soon as the frame
// is taken) and the fill-pattern callback, on the fake camera's thread, copies
// exactly that frame into the GVSP buffer, with the exposure start as the
// buffer timestamp (CLOCK_REALTIME ns, like the fake camera's own clock).
// A client's own software trigger with no rendered frame queued gets a black
// frame (counted frames_unrendered).
//
// The World's clock must be SteadyClock: the fake camera runs in real time.
// One per IPv4 address (UDP port 3956). Thread-safety: thread-safe.
#pragma once

#include <memory>
#include <string>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"
#include "polarig/drivers/registry.h"
#include "polarig/sim/world.h"

namespace polarig::sim::gige {

struct FakeGigeOptions {
  std::string address = "127.0.0.1";  // any 127.0.0.0/8 address on Linux
  std::string serial = "SIM0";        // device id becomes "Aravis-Fake-<serial>"
  drivers::DeviceConfig camera;       // the sim camera's config (calibration, params)
  double trigger_frequency_hz = 5000; // fake camera's trigger polling rate
  std::size_t queue_frames = 4;       // rendered frames waiting to be emitted
  double lost_packet_ratio = 0;       // GVSP packets dropped on purpose, 0..1
};

class FakeGigeCamera {
 public:
  // Starts the fake GV camera and opens (ray casts) the sim camera.
  static Result<std::unique_ptr<FakeGigeCamera>> create(std::shared_ptr<World> world, FakeGigeOptions options);
  ~FakeGigeCamera();  // the camera vanishes from the network
  FakeGigeCamera(const FakeGigeCamera&) = delete;
  FakeGigeCamera& operator=(const FakeGigeCamera&) = delete;

  const std::string& address() const;
  std::string deviceId() const;  // "Aravis-Fake-<serial>"
  drivers::CameraModel model() const;
  // Precomputes the sim's shading for a take's patterns (optional).
  Status prepareTake(const drivers::TakeContext& ctx);
  // The sim camera's ground truth (truth/<camera id>/...), as a sim camera
  // attaches it to a take.
  std::vector<drivers::Attachment> takeAttachments();

  // rendered, emitted, frames_dropped_queue_full, frames_not_streaming,
  // frames_emit_timeout, frames_unrendered, frames_size_mismatch, gvcp_wakes,
  // plus the sim camera's own counters prefixed "sim_".
  nlohmann::json counters() const;

  struct Impl;

 private:
  explicit FakeGigeCamera(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace polarig::sim::gige
