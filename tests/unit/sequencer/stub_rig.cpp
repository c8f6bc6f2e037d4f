#include "stub_rig.h"

#include <chrono>
#include <deque>
#include <thread>

namespace polarig::test {

using drivers::CameraBackend;
using drivers::DeviceConfig;
using drivers::DeviceKind;

// ---------------------------------------------------------------------------
// Back ends

class StubCamera final : public CameraBackend {
 public:
  ~StubCamera() override {
    {
      std::lock_guard lock(mutex_);
      stopping_ = true;
    }
    delayed_cv_.notify_all();
    if (delayed_thread_.joinable()) delayed_thread_.join();
  }
  StubCamera(StubWorld& world, const DeviceConfig& c) : world_(world), id_(c.id) {
    model_.calibration = c.calibration;
    model_.trigger_to_exposure_ns = c.params.value("t2e_ns", TimeNs{0});
    model_.exposure_ns = c.params.value("exposure_ns", TimeNs{kMillisecond});
    model_.readout_ns = c.params.value("readout_ns", TimeNs{2 * kMillisecond});
  }
  Status open() override {
    world_.registerCamera(this);
    return {};
  }
  void close() override {}
  drivers::CameraModel model() const override { return model_; }
  Status prepareTake(const drivers::TakeContext&) override {
    world_.notePrepared();
    return {};
  }
  Status start(drivers::FrameSink sink, std::shared_ptr<drivers::BufferPool> pool) override {
    std::lock_guard lock(mutex_);
    sink_ = std::move(sink);
    pool_ = std::move(pool);
    return {};
  }
  void stop() override {
    std::lock_guard lock(mutex_);
    sink_ = nullptr;
  }

  // Called from the stub trigger: delivers this trigger's frame at once.
  void expose(TimeNs trigger_ns, int trigger_number) {
    drivers::FrameSink sink;
    std::shared_ptr<drivers::BufferPool> pool;
    {
      std::lock_guard lock(mutex_);
      sink = sink_;
      pool = pool_;
    }
    if (!sink) return;
    const CameraScript s = world_.takeScript(id_, trigger_number);
    if (s.extra > 0) sink(makeFrame(*pool, trigger_ns - 10 * kSecond, drivers::FrameStatus::Ok));
    if (s.drop > 0) return;
    const TimeNs ts = trigger_ns + model_.trigger_to_exposure_ns + (s.late > 0 ? s.late_ns : 0);
    drivers::Frame f = makeFrame(*pool, ts, s.corrupt > 0 ? drivers::FrameStatus::Corrupt
                                                          : drivers::FrameStatus::Ok);
    if (s.delivery_delay_ns <= 0) {
      sink(std::move(f));
      return;
    }
    std::lock_guard lock(mutex_);
    delayed_.push_back({std::chrono::steady_clock::now() + std::chrono::nanoseconds(s.delivery_delay_ns),
                        std::move(f)});
    if (!delayed_thread_.joinable()) delayed_thread_ = std::thread([this] { deliverDelayed(); });
    delayed_cv_.notify_all();
  }

  const std::string& id() const { return id_; }

 private:
  drivers::Frame makeFrame(drivers::BufferPool& pool, TimeNs ts, drivers::FrameStatus status) {
    drivers::Frame f;
    f.camera = id_;
    f.sequence = sequence_++;
    f.timestamp_ns = ts;
    f.delivered_ns = world_.clock().now();
    f.width = model_.calibration.width;
    f.height = model_.calibration.height;
    f.bit_depth = model_.bit_depth;
    f.status = status;
    f.pixels = pool.tryAcquire();
    return f;
  }

  StubWorld& world_;
  std::string id_;
  // Frames held back by CameraScript::delivery_delay_ns, in trigger order.
  void deliverDelayed() {
    std::unique_lock lock(mutex_);
    while (!stopping_) {
      if (delayed_.empty()) {
        delayed_cv_.wait(lock);
        continue;
      }
      const auto due = delayed_.front().first;
      if (std::chrono::steady_clock::now() < due) {
        delayed_cv_.wait_until(lock, due);
        continue;
      }
      drivers::Frame f = std::move(delayed_.front().second);
      delayed_.pop_front();
      drivers::FrameSink sink = sink_;
      lock.unlock();
      if (sink) {
        f.delivered_ns = world_.clock().now();
        sink(std::move(f));
      }
      lock.lock();
    }
  }

  drivers::CameraModel model_;
  std::mutex mutex_;
  std::condition_variable delayed_cv_;
  std::deque<std::pair<std::chrono::steady_clock::time_point, drivers::Frame>> delayed_;
  std::thread delayed_thread_;
  bool stopping_ = false;
  drivers::FrameSink sink_;
  std::shared_ptr<drivers::BufferPool> pool_;
  std::uint64_t sequence_ = 0;
};

namespace {

class StubLight final : public drivers::LightBackend {
 public:
  StubLight(StubWorld& world, const DeviceConfig& c) : world_(world), id_(c.id) {}
  Status open() override { return {}; }
  void close() override {}
  Status setPattern(const Pattern& p, const std::vector<float>&) override {
    return world_.setPattern(id_, p);
  }
  Status recover() override {
    if (world_.lightDisconnected()) return deviceError(id_, "disconnected", "still gone");
    return {};
  }
  bool disconnected() const override { return world_.lightDisconnected(); }
  bool canSequence() const override { return world_.lightSequencing(); }
  Status uploadTable(const std::vector<std::vector<float>>& table) override {
    return world_.uploadTable(table.size());
  }
  Status selectEntry(std::size_t entry) override { return world_.selectEntry(entry); }
  Result<std::size_t> liveEntry() override { return world_.liveEntry(); }

 private:
  StubWorld& world_;
  std::string id_;
};

class StubPolarizer final : public drivers::PolarizerBackend {
 public:
  StubPolarizer(StubWorld& world, const DeviceConfig& c)
      : world_(world), switch_ns_(c.params.value("move_ns", c.timing.latency_ns)) {}
  Status open() override { return {}; }
  void close() override {}
  Status moveTo(Polarization target) override { return world_.moveTo(target); }
  Result<drivers::PolarizerReading> read() override { return world_.readPolarizer(switch_ns_); }

 private:
  StubWorld& world_;
  TimeNs switch_ns_;
};

class StubTrigger final : public drivers::TriggerBackend {
 public:
  explicit StubTrigger(StubWorld& world) : world_(world) {}
  Status open() override { return {}; }
  void close() override {}
  Result<TimeNs> fire() override {
    const TimeNs t = world_.fire();
    if (t < 0) return deviceError("trig0", "timeout", "stub trigger failed");
    return t;
  }

 private:
  StubWorld& world_;
};

}  // namespace

// ---------------------------------------------------------------------------
// World

void StubWorld::registerCamera(StubCamera* c) {
  std::lock_guard lock(mutex_);
  cameras_.push_back(c);
}

void StubWorld::scriptCamera(const std::string& id, CameraScript s) {
  std::lock_guard lock(mutex_);
  scripts_[id] = s;
}

void StubWorld::failLight(int count) {
  std::lock_guard lock(mutex_);
  light_fail_ = count;
}

void StubWorld::disconnectLightAt(int call) {
  std::lock_guard lock(mutex_);
  light_disconnect_at_ = call;
}

void StubWorld::setPolarizerStuck(bool stuck) {
  std::lock_guard lock(mutex_);
  stuck_ = stuck;
}

void StubWorld::failTrigger(int count) {
  std::lock_guard lock(mutex_);
  trigger_fail_ = count;
}

std::vector<Pattern> StubWorld::lightHistory() const {
  std::lock_guard lock(mutex_);
  return light_history_;
}

std::optional<Pattern> StubWorld::lightNow() const {
  std::lock_guard lock(mutex_);
  if (light_history_.empty()) return std::nullopt;
  return light_history_.back();
}

std::vector<TimeNs> StubWorld::triggers() const {
  std::lock_guard lock(mutex_);
  return triggers_;
}

std::vector<Polarization> StubWorld::moves() const {
  std::lock_guard lock(mutex_);
  return moves_;
}

int StubWorld::prepared() const {
  std::lock_guard lock(mutex_);
  return prepared_;
}

void StubWorld::notePrepared() {
  std::lock_guard lock(mutex_);
  ++prepared_;
}

TimeNs StubWorld::fire() {
  std::vector<StubCamera*> cams;
  int number = 0;
  const TimeNs t = clock_.now();
  {
    std::lock_guard lock(mutex_);
    if (trigger_fail_ > 0) {
      --trigger_fail_;
      return -1;
    }
    number = static_cast<int>(triggers_.size());
    triggers_.push_back(t);
    cams = cameras_;
    if (table_size_ > 0) {
      live_ = armed_;
      live_log_.push_back(armed_);
      if (skip_advances_ > 0)
        --skip_advances_;
      else
        armed_ = (armed_ + 1) % table_size_;
    }
  }
  for (StubCamera* c : cams) c->expose(t, number);
  return t;
}

CameraScript StubWorld::takeScript(const std::string& id, int trigger_number) {
  std::lock_guard lock(mutex_);
  auto it = scripts_.find(id);
  if (it == scripts_.end()) return {};
  CameraScript& s = it->second;
  CameraScript now;
  if (s.drop > 0 && trigger_number >= s.drop_after) {
    now.drop = 1;
    --s.drop;
  }
  if (s.corrupt > 0) {
    now.corrupt = 1;
    --s.corrupt;
  }
  if (s.late > 0) {
    now.late = 1;
    now.late_ns = s.late_ns;
    --s.late;
  }
  if (s.extra > 0) {
    now.extra = 1;
    --s.extra;
  }
  now.delivery_delay_ns = s.delivery_delay_ns;
  return now;
}

void StubWorld::makeLightSequencing() {
  std::lock_guard lock(mutex_);
  sequencing_ = true;
}
void StubWorld::skipLightAdvances(int count) {
  std::lock_guard lock(mutex_);
  skip_advances_ = count;
}
bool StubWorld::lightSequencing() const {
  std::lock_guard lock(mutex_);
  return sequencing_;
}
Status StubWorld::uploadTable(std::size_t entries) {
  std::lock_guard lock(mutex_);
  table_size_ = entries;
  armed_ = 0;
  live_.reset();
  return {};
}
Status StubWorld::selectEntry(std::size_t entry) {
  std::lock_guard lock(mutex_);
  if (entry >= table_size_) return paramError("entry", "out_of_range", "no table entry " + std::to_string(entry));
  armed_ = entry;
  ++selects_;
  return {};
}
Result<std::size_t> StubWorld::liveEntry() const {
  std::lock_guard lock(mutex_);
  if (!live_) return deviceError("light0", "no_pulse", "no pulse since the table was loaded");
  return *live_;
}
std::vector<std::size_t> StubWorld::liveEntries() const {
  std::lock_guard lock(mutex_);
  return live_log_;
}
int StubWorld::tableSelects() const {
  std::lock_guard lock(mutex_);
  return selects_;
}

Status StubWorld::setPattern(const std::string& id, const Pattern& p) {
  std::lock_guard lock(mutex_);
  table_size_ = 0;  // a direct pattern leaves sequenced mode, as a real controller does
  const int call = light_calls_++;
  if (light_disconnected_ || call == light_disconnect_at_) {
    light_disconnected_ = true;
    return deviceError(id, "disconnected", "Light " + id + " lost its link.");
  }
  if (light_fail_ > 0) {
    --light_fail_;
    return deviceError(id, "timeout", "Light " + id + " did not answer.");
  }
  light_history_.push_back(p);  // only what the light actually shows
  return {};
}

bool StubWorld::lightDisconnected() const {
  std::lock_guard lock(mutex_);
  return light_disconnected_;
}

Status StubWorld::moveTo(Polarization target) {
  std::lock_guard lock(mutex_);
  target_ = target;
  moved_at_ = clock_.now();
  moves_.push_back(target);
  return {};
}

drivers::PolarizerReading StubWorld::readPolarizer(TimeNs switch_ns) const {
  std::lock_guard lock(mutex_);
  drivers::PolarizerReading r;
  r.target = target_;
  // Stuck: the next move never arrives (where it stands now is fine).
  r.in_position = moved_at_ < 0 || (!stuck_ && clock_.now() >= moved_at_ + switch_ns);
  return r;
}

// ---------------------------------------------------------------------------
// Rig

std::unique_ptr<drivers::Rig> buildStubRig(StubWorld& world, const StubTimings& t) {
  drivers::BackendRegistry registry;
  registry.addCamera("stub", [&world](const DeviceConfig& c) -> Result<std::unique_ptr<CameraBackend>> {
    return std::unique_ptr<CameraBackend>(std::make_unique<StubCamera>(world, c));
  });
  registry.addLight("stub", [&world](const DeviceConfig& c) -> Result<std::unique_ptr<drivers::LightBackend>> {
    return std::unique_ptr<drivers::LightBackend>(std::make_unique<StubLight>(world, c));
  });
  registry.addPolarizer("stub", [&world](const DeviceConfig& c) -> Result<std::unique_ptr<drivers::PolarizerBackend>> {
    return std::unique_ptr<drivers::PolarizerBackend>(std::make_unique<StubPolarizer>(world, c));
  });
  registry.addTrigger("stub", [&world](const DeviceConfig&) -> Result<std::unique_ptr<drivers::TriggerBackend>> {
    return std::unique_ptr<drivers::TriggerBackend>(std::make_unique<StubTrigger>(world));
  });

  std::vector<DeviceConfig> devices;
  for (int i = 0; i < t.cameras; ++i) {
    DeviceConfig c;
    c.id = "cam" + std::to_string(i);
    c.kind = DeviceKind::Camera;
    c.backend = "stub";
    c.timing.latency_ns = t.trigger_to_exposure_ns;
    c.timing.timeout_ns = t.camera_timeout_ns;
    c.calibration.width = 4;
    c.calibration.height = 4;
    c.pool_frames = 16;
    // The second camera is a little slower, so latenciesOf must take the worst.
    c.params = {{"t2e_ns", t.trigger_to_exposure_ns},
                {"exposure_ns", t.exposure_ns},
                {"readout_ns", i == 1 ? t.readout_ns : t.readout_ns / 2}};
    c.where = "test: devices[" + std::to_string(i) + "]";
    devices.push_back(c);
  }
  DeviceConfig light;
  light.id = "light0";
  light.kind = DeviceKind::Light;
  light.backend = "stub";
  light.timing.latency_ns = t.settle_ns;
  devices.push_back(light);
  DeviceConfig pol;
  pol.id = "pol0";
  pol.kind = DeviceKind::Polarizer;
  pol.backend = "stub";
  pol.timing.latency_ns = t.switch_ns;
  pol.timing.timeout_ns = t.polarizer_timeout_ns;
  devices.push_back(pol);
  DeviceConfig trig;
  trig.id = "trig0";
  trig.kind = DeviceKind::Trigger;
  trig.backend = "stub";
  devices.push_back(trig);

  std::vector<Vec3> leds = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}, {-1, 0, 0}};
  auto rig = drivers::Rig::build(devices, leds, registry);
  if (!rig) return nullptr;
  if (!rig.value()->openAll()) return nullptr;
  return std::move(rig).value();
}

CaptureProtocol polarizedGradient15() {
  CaptureProtocol p;
  p.name = "polarized-gradient-15";
  p.shots.push_back({Pattern::dark(), Polarization::Cross});
  for (Polarization pol : {Polarization::Cross, Polarization::Parallel}) {
    p.shots.push_back({Pattern::full(), pol});
    for (int axis = 0; axis < 3; ++axis) {
      p.shots.push_back({Pattern::gradient(axis, 1), pol});
      p.shots.push_back({Pattern::gradient(axis, -1), pol});
    }
  }
  return p;
}

// ---------------------------------------------------------------------------
// Observer

void RecordingObserver::onTakeStarted(const sequencer::Plan& plan, TimeNs) {
  std::lock_guard lock(mutex_);
  plan_ = plan;
}

void RecordingObserver::onShotCaptured(sequencer::ShotCapture&& shot) {
  Captured c;
  c.index = shot.index;
  c.attempt = shot.attempt;
  for (const drivers::Frame& f : shot.frames) {
    c.cameras.push_back(f.camera);
    c.timestamps.push_back(f.timestamp_ns);
  }
  c.trigger_ns = shot.trigger_ns;
  c.deadline_ns = shot.trigger_deadline_ns;
  c.planned_offset_ns = shot.planned_offset_ns;
  c.planned_trigger_ns = shot.planned_trigger_ns;
  c.take_start_ns = shot.take_start_ns;
  c.skew_ns = shot.skew_ns;
  c.readback = shot.readback;
  std::size_t count = 0;
  {
    std::lock_guard lock(mutex_);
    captured_.push_back(c);
    count = captured_.size();
  }
  if (on_captured) on_captured(c, count);
}

void RecordingObserver::onShotFailed(int index, int attempt, const Error& why) {
  std::lock_guard lock(mutex_);
  failed_.push_back({index, attempt, why});
}

void RecordingObserver::onTakeEnded(const sequencer::TakeOutcome& outcome) {
  std::lock_guard lock(mutex_);
  outcome_ = outcome;
  busy_at_end_ = sequencer && sequencer->busy();
  cv_.notify_all();
}

bool RecordingObserver::waitEnded(int timeout_ms) {
  std::unique_lock lock(mutex_);
  return cv_.wait_for(lock, std::chrono::milliseconds(timeout_ms),
                      [&] { return outcome_.has_value(); });
}

std::vector<RecordingObserver::Captured> RecordingObserver::captured() const {
  std::lock_guard lock(mutex_);
  return captured_;
}

std::vector<RecordingObserver::Failed> RecordingObserver::failed() const {
  std::lock_guard lock(mutex_);
  return failed_;
}

std::optional<sequencer::TakeOutcome> RecordingObserver::outcome() const {
  std::lock_guard lock(mutex_);
  return outcome_;
}

std::optional<sequencer::Plan> RecordingObserver::plan() const {
  std::lock_guard lock(mutex_);
  return plan_;
}

}  // namespace polarig::test
