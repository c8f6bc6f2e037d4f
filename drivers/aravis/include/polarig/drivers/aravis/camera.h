// The "aravis" camera back end. Aravis objects stay in the .cpp (pimpl) so
// that users of this header need no GLib. Thread-safety: thread-safe. The
// wrapper serialises control calls; softwareTrigger() may be called from any
// thread (the take thread, through the "aravis-software" trigger); frames
// leave on the back end's own acquisition thread; a watchdog thread polls the
// link while the camera is open.
#pragma once

#include <memory>
#include <string>

#include "polarig/drivers/aravis/params.h"
#include "polarig/drivers/camera.h"

namespace polarig::drivers::aravis {

class AravisCamera final : public CameraBackend {
 public:
  AravisCamera(std::string id, AravisCameraParams params, CameraCalibration calibration);
  ~AravisCamera() override;

  Status open() override;
  void close() override;
  Status recover() override;
  nlohmann::json info() const override;
  nlohmann::json counters() const override;
  bool disconnected() const override;
  bool probeLink() override;

  CameraModel model() const override;
  Status start(FrameSink sink, std::shared_ptr<BufferPool> pool) override;
  void stop() override;

  // One software-trigger register write (TriggerSoftware), done by the
  // camera's trigger thread so that several cameras write at once and a
  // camera that stopped answering costs a link check, not Aravis's 2.5 s of
  // GVCP retries. begin hands the write over; await waits for it and returns
  // the host monotonic time just before the write. A write unanswered after
  // probe_timeout_ms gets a link check: no answer there, the link is lost
  // (`disconnected`); an answer, the write is waited for (Aravis bounds it).
  Status beginSoftwareTrigger();
  Result<TimeNs> awaitSoftwareTrigger();
  Result<TimeNs> softwareTrigger();  // begin + await
  const std::string& id() const;

  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

// Open aravis cameras by device id, process-wide, for the trigger back ends.
// Calls `fn` with the camera under the registry lock (so it cannot close
// meanwhile). NotFound when no open aravis camera has that id.
Status withOpenCamera(const std::string& id, const std::function<Status(AravisCamera&)>& fn);

}  // namespace polarig::drivers::aravis
