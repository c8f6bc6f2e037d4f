// The role wrappers: every call into a back end goes through Device::guarded
// under the device's call mutex, so back ends see one call at a time.
#include <spdlog/spdlog.h>

#include "polarig/drivers/camera.h"
#include "polarig/drivers/light.h"
#include "polarig/drivers/polarizer.h"
#include "polarig/drivers/trigger.h"

namespace polarig::drivers {

Camera::Camera(std::string id, std::string backend_name, DeviceTiming timing,
               std::unique_ptr<CameraBackend> backend, std::size_t pool_frames)
    : Device(std::move(id), DeviceKind::Camera, std::move(backend_name), timing),
      backend_(std::move(backend)),
      pool_frames_(pool_frames) {}

CameraModel Camera::model() const {
  std::lock_guard<PiMutex> g(call_mutex_);
  return backend_->model();
}

Status Camera::prepareTake(const TakeContext& ctx) {
  std::lock_guard<PiMutex> g(call_mutex_);
  return guarded("prepare", [&] { return backend_->prepareTake(ctx); });
}

Status Camera::start(FrameSink sink) {
  std::lock_guard<PiMutex> g(call_mutex_);
  if (!pool_) {
    const std::size_t bytes = backend_->model().frameBytes();
    if (bytes == 0) return deviceError(id(), "bad_config", id() + ": frame size is zero");
    pool_ = BufferPool::create(pool_frames_, bytes);
    if (!pool_->locked())
      spdlog::warn("{}: its {} frame buffers ({:.0f} MiB) could not be locked in RAM (RLIMIT_MEMLOCK, "
                   "see `ulimit -l`); they can be paged out between takes and faulted in again mid-take",
                   id(), pool_frames_, static_cast<double>(pool_frames_ * bytes) / (1 << 20));
  }
  // Count what arrives here, where every back end's frames pass.
  FrameSink counted = [this, sink = std::move(sink)](Frame&& f) {
    counters().add(f.status == FrameStatus::Ok ? "frames_delivered" : "frames_corrupt");
    sink(std::move(f));
  };
  return guarded("start", [&] { return backend_->start(std::move(counted), pool_); });
}

void Camera::stop() {
  std::lock_guard<PiMutex> g(call_mutex_);
  try {
    backend_->stop();
  } catch (const std::exception& e) {
    spdlog::warn("device {}: stop threw: {}", id(), e.what());
  }
}

std::vector<Attachment> Camera::takeAttachments() {
  std::lock_guard<PiMutex> g(call_mutex_);
  try {
    return backend_->takeAttachments();
  } catch (const std::exception& e) {
    spdlog::warn("device {}: attachments failed: {}", id(), e.what());
    return {};
  }
}

Light::Light(std::string id, std::string backend_name, DeviceTiming timing,
             std::unique_ptr<LightBackend> backend, std::vector<Vec3> leds)
    : Device(std::move(id), DeviceKind::Light, std::move(backend_name), timing),
      backend_(std::move(backend)),
      leds_(std::move(leds)) {}

Status Light::setPattern(const Pattern& pattern) {
  if (pattern.kind == Pattern::Kind::Point && pattern.led >= static_cast<int>(leds_.size()))
    return paramError("pattern", "unknown_pattern",
                      "LED " + std::to_string(pattern.led) + " does not exist on this rig");
  const std::vector<float> intensities = pattern.intensities(leds_);
  std::lock_guard<PiMutex> g(call_mutex_);
  return guarded("set_pattern", [&] { return backend_->setPattern(pattern, intensities); });
}

Status LightBackend::uploadTable(const std::vector<std::vector<float>>&) {
  return makeError(ErrorCode::NotAllowed, "unsupported", "this light controller cannot sequence a pattern table");
}
Status LightBackend::selectEntry(std::size_t) {
  return makeError(ErrorCode::NotAllowed, "unsupported", "this light controller cannot sequence a pattern table");
}
Result<std::size_t> LightBackend::liveEntry() {
  return makeError(ErrorCode::NotAllowed, "unsupported", "this light controller cannot sequence a pattern table");
}

bool Light::canSequence() const {
  std::lock_guard<PiMutex> g(call_mutex_);
  return backend_->canSequence();
}

// Asked of a light that cannot sequence, these are a wrong request, not a
// device fault: answered here, without touching the back end or its state.
static Error notSequencing(const std::string& id) {
  return makeError(ErrorCode::NotAllowed, "unsupported",
                   id + ": this light controller cannot sequence a pattern table");
}

Status Light::uploadTable(const std::vector<Pattern>& patterns) {
  if (!canSequence()) return notSequencing(id());
  std::vector<std::vector<float>> table;
  table.reserve(patterns.size());
  for (const Pattern& p : patterns) {
    if (p.kind == Pattern::Kind::Point && p.led >= static_cast<int>(leds_.size()))
      return paramError("pattern", "unknown_pattern",
                        "LED " + std::to_string(p.led) + " does not exist on this rig");
    table.push_back(p.intensities(leds_));
  }
  std::lock_guard<PiMutex> g(call_mutex_);
  return guarded("upload_table", [&] { return backend_->uploadTable(table); });
}

Status Light::selectEntry(std::size_t entry) {
  if (!canSequence()) return notSequencing(id());
  std::lock_guard<PiMutex> g(call_mutex_);
  return guarded("select_entry", [&] { return backend_->selectEntry(entry); });
}

Result<std::size_t> Light::liveEntry() {
  if (!canSequence()) return notSequencing(id());
  std::lock_guard<PiMutex> g(call_mutex_);
  std::size_t entry = 0;
  Status st = guarded("live_entry", [&]() -> Status {
    auto r = backend_->liveEntry();
    if (!r) return std::move(r).error();
    entry = r.value();
    return {};
  });
  if (!st) return std::move(st).error();
  return entry;
}

Polarizer::Polarizer(std::string id, std::string backend_name, DeviceTiming timing,
                     std::unique_ptr<PolarizerBackend> backend)
    : Device(std::move(id), DeviceKind::Polarizer, std::move(backend_name), timing),
      backend_(std::move(backend)) {}

Status Polarizer::moveTo(Polarization target) {
  std::lock_guard<PiMutex> g(call_mutex_);
  Status st = guarded("move", [&] { return backend_->moveTo(target); });
  if (st) commanded_.store(target);
  return st;
}

Result<PolarizerReading> Polarizer::read() {
  std::lock_guard<PiMutex> g(call_mutex_);
  PolarizerReading reading;
  Status st = guarded("read", [&]() -> Status {
    auto r = backend_->read();
    if (!r) return std::move(r).error();
    reading = r.value();
    return {};
  });
  if (!st) return std::move(st).error();
  return reading;
}

TriggerOutput::TriggerOutput(std::string id, std::string backend_name, DeviceTiming timing,
                             std::unique_ptr<TriggerBackend> backend)
    : Device(std::move(id), DeviceKind::Trigger, std::move(backend_name), timing),
      backend_(std::move(backend)) {}

Result<TimeNs> TriggerOutput::fire() {
  std::lock_guard<PiMutex> g(call_mutex_);
  TimeNs t = 0;
  Status st = guarded("fire", [&]() -> Status {
    auto r = backend_->fire();
    if (!r) return std::move(r).error();
    t = r.value();
    return {};
  });
  if (!st) return std::move(st).error();
  return t;
}

Result<std::vector<ExposureEdge>> TriggerBackend::exposureEdges(TimeNs, TimeNs) {
  return std::vector<ExposureEdge>{};
}

Result<std::vector<ExposureEdge>> TriggerOutput::exposureEdges(TimeNs fired_ns, TimeNs deadline_ns) {
  std::lock_guard<PiMutex> g(call_mutex_);
  std::vector<ExposureEdge> edges;
  Status st = guarded("exposure_edges", [&]() -> Status {
    auto r = backend_->exposureEdges(fired_ns, deadline_ns);
    if (!r) return std::move(r).error();
    edges = std::move(r).value();
    return {};
  });
  if (!st) return std::move(st).error();
  return edges;
}

}  // namespace polarig::drivers
