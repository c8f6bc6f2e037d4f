#include "capture_service.h"

#include <random>
#include <sstream>

#include <spdlog/spdlog.h>

#include "params.h"
#include "polarig/geometry/calibration.h"

namespace polarig::daemon {

namespace fs = std::filesystem;

std::string toString(RigState s) {
  switch (s) {
    case RigState::Idle: return "idle";
    case RigState::Capturing: return "capturing";
    case RigState::Paused: return "paused";
    case RigState::Holding: return "holding";
    case RigState::Fault: return "fault";
  }
  return "idle";
}

namespace {

Error notAllowed(const std::string& reason, const std::string& message) {
  return makeError(ErrorCode::NotAllowed, reason, message);
}

std::string randomHex(int bytes) {
  std::random_device rd;
  std::ostringstream s;
  for (int i = 0; i < bytes; ++i) {
    char buf[3];
    std::snprintf(buf, sizeof buf, "%02x", rd() & 0xff);
    s << buf;
  }
  return s.str();
}

std::string statusName(sequencer::TakeStatus s) { return sequencer::toString(s); }

}  // namespace

json CaptureService::QueueItem::toJson() const {
  json j = {{"item_id", item_id}, {"expression", expression}, {"protocol", protocol}, {"hold", hold}};
  if (!prompt.empty()) j["prompt"] = prompt;
  return j;
}

struct CaptureService::TakeRun {
  std::string take_id;
  std::string expression;
  std::string protocol;
  QueueItem item;        // the queue item it came from (item_id empty: capture.start)
  fs::path path;
  std::optional<Error> storage_error;  // a shot whose frames could not be written
  int shots = 0;
  int stored = 0;
  std::unique_ptr<storage::TakeRecorder> recorder;
  std::unique_ptr<Observer> observer;
};

// Receives the sequencer's callbacks for one take (on the sequencer thread)
// and turns them into storage work and events; never blocks on disk.
class CaptureService::Observer final : public sequencer::TakeObserver {
 public:
  Observer(CaptureService& svc, std::shared_ptr<TakeRun> run) : svc_(svc), run_(std::move(run)) {}

  void onTakeStarted(const sequencer::Plan& plan, TimeNs /*started_ns*/) override {
    spdlog::info("[{}] take started: {} shots, planned {:.1f} ms", run_->take_id, plan.shots.size(),
                 nsToMs(plan.duration_ns));
    svc_.publish_("take.started", {{"take_id", run_->take_id},
                                   {"expression", run_->expression},
                                   {"protocol", run_->protocol},
                                   {"shots", plan.shots.size()},
                                   {"planned_duration_ms", nsToMs(plan.duration_ns)},
                                   {"path", run_->path.string()}});
  }

  void onShotCaptured(sequencer::ShotCapture&& shot) override {
    storage::TakeRecorder::ShotIn in;
    in.index = shot.index;
    in.pattern = shot.spec.pattern.name();
    in.polarization = toString(shot.spec.polarization);
    in.file_stem = shot.spec.fileStem(shot.index);
    json frame_times = json::array();
    for (const auto& f : shot.frames)
      frame_times.push_back({{"camera", f.camera}, {"timestamp_ns", f.timestamp_ns},
                             {"exposure_offset_ms", nsToMs(f.timestamp_ns - shot.take_start_ns)},
                             {"delivered_offset_ms", nsToMs(f.delivered_ns - shot.take_start_ns)}});
    in.timing = {{"trigger_time_ns", shot.trigger_ns},
                 {"attempt", shot.attempt},
                 {"planned_ms", nsToMs(shot.planned_offset_ns)},
                 {"actual_ms", nsToMs(shot.trigger_ns - shot.take_start_ns)},
                 {"trigger_deadline_ns", shot.trigger_deadline_ns},
                 {"trigger_error_us", static_cast<double>(shot.trigger_ns - shot.trigger_deadline_ns) / 1e3},
                 {"skew_us", static_cast<double>(shot.skew_ns) / 1e3},
                 {"frame_times", frame_times}};
    if (!shot.readback.empty()) in.timing["readback"] = shot.readback;
    in.frames = std::move(shot.frames);
    const std::string pattern = in.pattern, polarization = in.polarization;
    const int index = shot.index;
    auto run = run_;
    CaptureService* svc = &svc_;
    run->recorder->addShot(std::move(in), [svc, run, index, pattern, polarization](
                                              const json& entry, const std::optional<Error>& error) {
      if (error) {
        spdlog::error("[{}] shot {} not stored: {}", run->take_id, index, error->message);
        {
          std::lock_guard<std::mutex> g(svc->mutex_);
          if (!run->storage_error) run->storage_error = *error;
        }
        svc->publish_("storage.error", {{"take_id", run->take_id}, {"shot", index},
                                        {"reason", error->reason}, {"message", error->message}});
        return;
      }
      json frames = json::array();
      for (const auto& f : entry.value("frames", json::array()))
        frames.push_back({{"camera", f.value("camera", "")},
                          {"file", (run->path / f.value("file", "")).string()},
                          {"timestamp_ns", f.value("timestamp_ns", 0)}});
      int done = 0;
      {
        std::lock_guard<std::mutex> g(svc->mutex_);
        done = ++run->stored;
        svc->counters_["frames_written"] += frames.size();
      }
      svc->publish_("shot.completed", {{"take_id", run->take_id}, {"shot", index},
                                       {"shots_done", done}, {"shots", run->shots},
                                       {"pattern", pattern}, {"polarization", polarization},
                                       {"frames", frames}});
    });
  }

  void onShotFailed(int index, int attempt, const Error& why) override {
    spdlog::warn("[{}] shot {} attempt {} failed: {}", run_->take_id, index, attempt, why.message);
    svc_.publish_("shot.failed", {{"take_id", run_->take_id}, {"shot", index}, {"attempt", attempt},
                                  {"reason", why.reason}, {"device", why.device},
                                  {"message", why.message}});
  }

  void onTakeEnded(const sequencer::TakeOutcome& outcome) override {
    // Finishing means waiting for the frame writer: not on this thread.
    auto run = run_;
    CaptureService* svc = &svc_;
    svc_.worker_.post([svc, run, outcome] { svc->takeEnded(run, outcome); });
  }

 private:
  CaptureService& svc_;
  std::shared_ptr<TakeRun> run_;
};

CaptureService::CaptureService(const config::RigConfig& config, drivers::Rig& rig,
                               sequencer::Sequencer& sequencer, storage::SessionStore& store,
                               storage::FrameWriter& writer, Publish publish)
    : config_(config), rig_(rig), sequencer_(sequencer), store_(store), writer_(writer),
      publish_(std::move(publish)) {
  for (const char* c : {"takes_complete", "takes_failed", "takes_aborted", "takes_interrupted",
                        "frames_written"})
    counters_[c] = 0;
  std::lock_guard<std::mutex> g(mutex_);
  state_ = derivedIdleStateLocked();
}

CaptureService::~CaptureService() { worker_.stop(); }

void CaptureService::setEventsDroppedSource(std::function<std::uint64_t()> f) {
  std::lock_guard<std::mutex> g(mutex_);
  events_dropped_ = std::move(f);
}

// ---------------------------------------------------------------- rig, devices

Result<json> CaptureService::rigInfo() const {
  json devices = json::array();
  for (drivers::Device* d : rig_.all())
    devices.push_back({{"id", d->id()}, {"kind", drivers::toString(d->kind())}, {"backend", d->backendName()}});
  json protocols = json::array();
  for (const auto& [name, p] : config_.protocols) protocols.push_back(name);
  return json{{"name", config_.name},
              {"version", POLARIG_VERSION},
              {"api", 1},
              {"sim", rig_.allSimulated()},
              {"devices", devices},
              {"protocols", protocols},
              {"default_protocol", config_.default_protocol},
              {"config", config_.source},
              {"storage_root", store_.root().string()},
              {"leds", rig_.leds().size()}};
}

Result<json> CaptureService::rigStatus() const {
  std::lock_guard<std::mutex> g(mutex_);
  return statusLocked();
}

json CaptureService::statusLocked() const {
  json session = nullptr;
  if (auto s = store_.current())
    session = {{"session_id", s->session_id}, {"subject", s->subject}, {"path", s->path.string()},
               {"takes", s->takes}};
  json take = nullptr;
  if (current_)
    take = {{"take_id", current_->take_id}, {"expression", current_->expression},
            {"shot", current_->stored}, {"shots", current_->shots}};
  json counters = counters_;
  const auto seq = sequencer_.counters();
  counters["frames_dropped"] = seq.frames_dropped;
  counters["frames_unexpected"] = seq.frames_unexpected;
  counters["shots_retaken"] = seq.shots_retaken;
  counters["probe_frames"] = seq.probe_frames;
  counters["frame_inbox_overflow"] = seq.inbox_overflow;
  counters["events_dropped"] = events_dropped_ ? events_dropped_() : 0;
  counters["frames_queued"] = writer_.queued();
  counters["frame_write_errors"] = writer_.writeErrors();
  if (recon_) {
    const json recon = recon_->counters();  // a range-for would not keep a temporary alive
    for (const auto& [k, v] : recon.items()) counters[k] = v;
  }
  json queue = {{"items", queue_.size()}, {"running", queue_running_}};
  if (holding_) queue["holding"] = holding_->toJson();
  json status = {{"state", toString(state_)}, {"session", session}, {"take", take},
                 {"queue", queue}, {"counters", counters}};
  if (lock_key_) status["lock"] = {{"owner", lock_owner_}};
  // Derived from everything above, so it changes exactly when they do.
  status["status_uid"] = std::to_string(std::hash<std::string>{}(status.dump()));
  return status;
}

Result<json> CaptureService::devicesList() const {
  json list = json::array();
  for (drivers::Device* d : rig_.all()) {
    json j = d->describe();
    if (d->kind() == drivers::DeviceKind::Camera) {
      auto* cam = static_cast<drivers::Camera*>(d);
      const auto m = cam->model();
      j["info"]["width"] = m.calibration.width;
      j["info"]["height"] = m.calibration.height;
      j["info"]["pixel_format"] = m.pixel_format;
      j["info"]["bit_depth"] = m.bit_depth;
      j["info"]["exposure_ms"] = nsToMs(m.exposure_ns);
      j["info"]["readout_ms"] = nsToMs(m.readout_ns);
      if (const auto& pool = cam->pool()) {
        j["counters"]["buffers_in_use"] = pool->inUse();
        j["counters"]["buffers_peak"] = pool->peakInUse();
        j["counters"]["buffers_exhausted"] = pool->exhausted();
        j["info"]["buffer_pool_frames"] = pool->capacity();
      }
    }
    list.push_back(std::move(j));
  }
  return json{{"devices", list}};
}

Result<json> CaptureService::devicesSet(const json& params) {
  auto id = needString(params, "id");
  if (!id) return std::move(id).error();
  drivers::Device* d = rig_.find(id.value());
  if (!d) return makeError(ErrorCode::NotFound, "no_such_device", "no device \"" + id.value() + "\" on this rig");
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (current_ || sequencer_.busy())
      return notAllowed("busy", "a take is running: manual control waits until it ends");
  }
  if (d->kind() == drivers::DeviceKind::Light) {
    auto p = needString(params, "pattern");
    if (!p) return std::move(p).error();
    auto pattern = parsePattern(p.value(), static_cast<int>(rig_.leds().size()));
    if (!pattern) return std::move(pattern).error();
    if (auto st = rig_.light().setPattern(pattern.value()); !st) return std::move(st).error();
    return json{{"id", d->id()}, {"pattern", pattern->name()}};
  }
  if (d->kind() == drivers::DeviceKind::Polarizer) {
    auto s = needString(params, "state");
    if (!s) return std::move(s).error();
    auto pol = parsePolarization(s.value());
    if (!pol) return paramError("state", "wrong_type", "\"state\" must be \"cross\" or \"parallel\"");
    if (auto st = rig_.polarizer().moveTo(*pol); !st) return std::move(st).error();
    return json{{"id", d->id()}, {"state", toString(*pol)}};
  }
  return paramError("id", "not_settable",
                    "devices.set controls lights (pattern) and the polarizer (state); \"" + d->id() +
                        "\" is a " + drivers::toString(d->kind()));
}

// ------------------------------------------------------------------- sessions

Result<json> CaptureService::sessionOpen(const json& params) {
  auto subject = needName(params, "subject");
  if (!subject) return std::move(subject).error();
  auto op = optString(params, "operator");
  if (!op) return std::move(op).error();
  auto notes = optString(params, "notes");
  if (!notes) return std::move(notes).error();
  json meta = {{"operator", op.value().value_or("")}, {"notes", notes.value().value_or("")}};
  std::lock_guard<std::mutex> g(mutex_);
  auto s = store_.openSession(subject.value(), meta);
  if (!s) return std::move(s).error();
  spdlog::info("session {} opened for {}", s->session_id, s->subject);
  publish_("session.opened", {{"session_id", s->session_id}, {"subject", s->subject}, {"path", s->path.string()}});
  return json{{"session_id", s->session_id}, {"path", s->path.string()}};
}

Result<json> CaptureService::sessionClose(const json&) {
  std::lock_guard<std::mutex> g(mutex_);
  if (!store_.current()) return notAllowed("no_session", "no session is open");
  if (current_ || queue_running_ || holding_ || paused_)
    return notAllowed("busy", "a take or the queue is still running: stop or abort it first");
  auto s = store_.closeSession();
  if (!s) return std::move(s).error();
  spdlog::info("session {} closed after {} takes", s->session_id, s->takes);
  publish_("session.closed", {{"session_id", s->session_id}, {"takes", s->takes}});
  return json{{"session_id", s->session_id}, {"takes", s->takes}};
}

Result<json> CaptureService::sessionGet(const json& params) const {
  auto id = optString(params, "session_id");
  if (!id) return std::move(id).error();
  if (!id.value() && !store_.current()) return notAllowed("no_session", "no session is open; name one with session_id");
  auto m = store_.sessionManifest(id.value());
  if (!m) return m;
  // Every path in a result is absolute (PROTOCOL.md); the file keeps them relative.
  json manifest = std::move(m).value();
  const std::string subject = manifest.value("subject", "");
  const std::string session_id = manifest.value("session_id", "");
  const fs::path base = store_.root() / subject / session_id;
  manifest["path"] = base.string();
  if (manifest.contains("takes") && manifest["takes"].is_array())
    for (auto& t : manifest["takes"])
      if (t.contains("path") && t["path"].is_string()) t["path"] = (base / t["path"].get<std::string>()).string();
  return manifest;
}

Result<json> CaptureService::sessionList(const json& params) const {
  auto subject = optString(params, "subject");
  if (!subject) return std::move(subject).error();
  if (subject.value() && !isValidName(*subject.value()))
    return paramError("subject", "invalid_name", "\"subject\" is not a valid name");
  json list = json::array();
  for (const auto& s : store_.listSessions(subject.value()))
    list.push_back({{"session_id", s.session_id}, {"subject", s.subject}, {"path", s.path.string()},
                    {"takes", s.takes}, {"closed", s.closed}});
  return json{{"sessions", list}};
}

// -------------------------------------------------------------------- capture

Result<CaptureProtocol> CaptureService::protocolFor(const json& params, const std::string& field) const {
  auto name = optString(params, "protocol");
  if (!name) return std::move(name).error();
  const std::string n = name.value().value_or(config_.default_protocol);
  auto it = config_.protocols.find(n);
  if (it == config_.protocols.end()) {
    std::string known;
    for (const auto& [k, v] : config_.protocols) known += (known.empty() ? "" : ", ") + k;
    return paramError(field, "unknown_protocol", "no capture protocol \"" + n + "\" (known: " + known + ")");
  }
  return it->second;
}

Status CaptureService::recoverDevices() {
  for (drivers::Device* d : rig_.all()) {
    if (d->state() == drivers::DeviceState::Ok) continue;
    if (auto st = d->recover(); !st) {
      Error e = std::move(st).error();
      if (e.device.empty()) e.device = d->id();
      e.code = ErrorCode::DeviceFault;
      return e;
    }
  }
  return {};
}

Result<json> CaptureService::beginTakeLocked(const QueueItem& item) {
  const std::string& expression = item.expression;
  json pp = {{"protocol", item.protocol}};
  auto protocol = protocolFor(pp, "protocol");
  if (!protocol) return std::move(protocol).error();
  if (auto st = recoverDevices(); !st) return std::move(st).error();

  storage::TakeHeader header;
  header.expression = expression;
  json shots = json::array();
  for (const auto& s : protocol->shots)
    shots.push_back({{"pattern", s.pattern.name()}, {"polarization", toString(s.polarization)}});
  header.protocol = {{"name", protocol->name}, {"shots", shots}};
  header.leds = json::array();
  for (const auto& w : rig_.leds()) header.leds.push_back({w[0], w[1], w[2]});
  header.cameras = json::array();
  for (drivers::Camera* c : rig_.cameras()) {
    const auto m = c->model();
    const auto& k = m.calibration;
    header.cameras.push_back({{"id", c->id()}, {"width", k.width}, {"height", k.height},
                              {"pixel_format", m.pixel_format}, {"bit_depth", m.bit_depth},
                              {"black_level", m.black_level},
                              {"intrinsics", {{"fx", k.fx}, {"fy", k.fy}, {"cx", k.cx}, {"cy", k.cy}}},
                              {"rotation", k.rotation}, {"translation", k.translation},
                              {"backend", c->backendName()},
                              {"exposure_ms", nsToMs(m.exposure_ns)}, {"readout_ms", nsToMs(m.readout_ns)}});
  }
  json calibration;
  if (!config_.calibration_file.empty()) {
    // Read per take: a recalibration lands without a restart; a bad file
    // fails the take's start naming it.
    const std::string file = config_.calibration_file.string();
    auto cal = geometry::readCalibration(config_.calibration_file);
    if (!cal) return std::move(cal).error();
    auto applied = geometry::applyCalibration(cal.value(), file, header.cameras);
    if (!applied) return std::move(applied).error();
    calibration = std::move(applied).value();
  }
  const sequencer::Plan plan = sequencer_.preview(protocol.value());
  header.plan = plan.toJson();
  header.extra = {{"provenance", {{"daemon", "polarigd " POLARIG_VERSION}, {"rig", config_.name},
                                  {"config", config_.source}, {"sim", rig_.allSimulated()}}}};
  if (!calibration.is_null()) header.extra["calibration"] = calibration;
  auto recorder = store_.beginTake(header);
  if (!recorder) return std::move(recorder).error();

  auto run = std::make_shared<TakeRun>();
  run->take_id = recorder.value()->takeId();
  run->path = recorder.value()->path();
  run->expression = expression;
  run->protocol = protocol->name;
  run->item = item;
  run->shots = static_cast<int>(protocol->shots.size());
  run->recorder = std::move(recorder).value();
  run->observer = std::make_unique<Observer>(*this, run);

  sequencer::TakeRequest req{run->take_id, protocol.value(), false};
  if (auto st = sequencer_.startTake(req, run->observer.get()); !st) {
    const json error = {{"reason", st.error().reason}, {"message", st.error().message}};
    (void)run->recorder->finish("failed", {{"error", error}});
    (void)store_.takeEnded(run->take_id, "failed");
    publish_("take.failed", {{"take_id", run->take_id}, {"status", "failed"}, {"path", run->path.string()},
                             {"shots", 0}, {"error", error}});
    return std::move(st).error();
  }
  current_ = run;
  setStateLocked(RigState::Capturing);
  spdlog::info("[{}] take accepted ({}, {} shots) in {}", run->take_id, run->protocol, run->shots, run->path.string());
  return json{{"take_id", run->take_id}, {"path", run->path.string()}, {"shots", run->shots},
              {"planned_duration_ms", nsToMs(plan.duration_ns)}};
}

Result<json> CaptureService::captureStart(const json& params) {
  auto expression = needName(params, "expression");
  if (!expression) return std::move(expression).error();
  auto protocol = protocolFor(params, "protocol");
  if (!protocol) return std::move(protocol).error();
  std::lock_guard<std::mutex> g(mutex_);
  if (shutting_down_) return notAllowed("busy", "the daemon is stopping");
  if (!store_.current()) return notAllowed("no_session", "open a session first (session.open)");
  if (current_ || sequencer_.busy() || queue_running_ || holding_)
    return notAllowed("busy", "a take or the queue is running: add takes to the queue instead");
  if (paused_) return notAllowed("busy", "capture is paused: resume or abort first");
  return beginTakeLocked(QueueItem{"", expression.value(), protocol->name, false, ""});
}

void CaptureService::recordQc(const std::string& take_id, const std::filesystem::path& take_dir, const json& qc) {
  if (auto st = store_.setTakeQc(take_dir, qc); !st)
    spdlog::error("[{}] qc not recorded in take.json: {}", take_id, st.error().message);
  std::lock_guard<std::mutex> g(mutex_);
  if (auto it = ended_.find(take_id); it != ended_.end()) it->second["qc"] = qc;
}

json CaptureService::takeResultLocked(const std::string& take_id) const {
  auto it = ended_.find(take_id);
  return it == ended_.end() ? json() : it->second;
}

void CaptureService::captureWait(const json& params, Answer answer) {
  auto id = needString(params, "take_id");
  if (!id) return answer(std::move(id).error());
  auto timeout = optNumber(params, "timeout_s");
  if (!timeout) return answer(std::move(timeout).error());
  if (timeout.value() && *timeout.value() < 0)
    return answer(paramError("timeout_s", "wrong_type", "\"timeout_s\" must not be negative"));
  std::unique_lock<std::mutex> lock(mutex_);
  if (json r = takeResultLocked(id.value()); !r.is_null()) {
    lock.unlock();
    return answer(r);
  }
  const bool running = current_ && current_->take_id == id.value();
  if (!running) {
    // A take of an earlier daemon run: answer from its manifest on disk.
    auto path = store_.takePath(id.value());
    if (!path) return answer(makeError(ErrorCode::NotFound, "no_such_take", "no take \"" + id.value() + "\""));
    auto text = readFile(path.value() / "take.json");
    if (!text) return answer(std::move(text).error());
    const json m = json::parse(text.value(), nullptr, false);
    if (m.is_discarded()) return answer(makeError(ErrorCode::Storage, "io_error", "take.json of " + id.value() + " is unreadable"));
    const std::string status = m.value("status", "");
    if (status == "capturing")
      return answer(notAllowed("timeout", "take " + id.value() + " is still being written"));
    json r = {{"take_id", id.value()}, {"status", status}, {"path", path.value().string()},
              {"shots", m.value("shots", json::array()).size()}, {"qc", m.value("qc", json(nullptr))}};
    if (m.contains("error")) r["error"] = m.at("error");
    return answer(r);
  }
  const double t = timeout.value().value_or(3600.0);
  std::uint64_t key = next_waiter_++;
  waiters_.emplace(id.value(), std::make_pair(key, std::move(answer)));
  const std::string take_id = id.value();
  worker_.postAt(SteadyClock::instance().now() + static_cast<TimeNs>(t * 1e9), [this, take_id, key] {
    Answer a;
    {
      std::lock_guard<std::mutex> g(mutex_);
      auto [b, e] = waiters_.equal_range(take_id);
      for (auto it = b; it != e; ++it)
        if (it->second.first == key) {
          a = std::move(it->second.second);
          waiters_.erase(it);
          break;
        }
    }
    if (a) a(notAllowed("timeout", "take " + take_id + " has not ended yet"));
  });
}

Result<json> CaptureService::capturePause(const json& params) {
  auto mode = optString(params, "mode");
  if (!mode) return std::move(mode).error();
  const std::string m = mode.value().value_or("deferred");
  if (m != "deferred" && m != "immediate")
    return paramError("mode", "wrong_type", "\"mode\" must be \"deferred\" or \"immediate\"");
  std::lock_guard<std::mutex> g(mutex_);
  if (paused_) return json{{"state", "paused"}, {"mode", m}};
  if (!current_ && !queue_running_ && !holding_)
    return notAllowed("not_running", "nothing is capturing: there is nothing to pause");
  if (m == "immediate" && current_) {
    // Stop after the current shot; the expression is captured again from its
    // first shot on resume (a face does not hold still across a pause).
    retake_ = current_->item;
    retake_->hold = false;  // the operator resumes explicitly: no second prompt
    retake_for_ = current_->take_id;
    paused_ = true;
    sequencer_.requestStop(sequencer::StopRequest::AfterShot);
  } else if (current_) {
    pause_after_take_ = true;
  } else {
    paused_ = true;
    if (holding_) queue_.push_front(*holding_);  // held again after resume
    holding_.reset();
    setStateLocked(RigState::Paused);
  }
  spdlog::info("capture pause requested ({})", m);
  return json{{"mode", m}, {"state", toString(state_)}};
}

Result<json> CaptureService::captureResume(const json&) {
  std::lock_guard<std::mutex> g(mutex_);
  if (pause_after_take_ && current_) {
    pause_after_take_ = false;  // the pause had not taken effect yet
    return json{{"state", toString(state_)}};
  }
  if (!paused_) return notAllowed("not_paused", "capture is not paused");
  if (current_) {
    // The interrupted take is still being saved; resume as soon as it is.
    resume_when_ended_ = true;
    return json{{"state", toString(state_)}, {"resuming", true}};
  }
  return resumeLocked();
}

Result<json> CaptureService::resumeLocked() {
  paused_ = false;
  if (retake_) {
    QueueItem item = *retake_;
    retake_.reset();
    if (!store_.current()) {
      setStateLocked(derivedIdleStateLocked());
      return notAllowed("no_session", "the session was closed while paused");
    }
    auto r = beginTakeLocked(item);
    if (!r) {
      retake_ = item;
      paused_ = true;
      return r;
    }
    return json{{"state", toString(state_)}, {"retake", r.value()}};
  }
  setStateLocked(derivedIdleStateLocked());
  advanceLocked();
  return json{{"state", toString(state_)}};
}

Result<json> CaptureService::captureAbort(const json&) {
  std::lock_guard<std::mutex> g(mutex_);
  const bool anything = current_ || queue_running_ || holding_ || paused_;
  if (!anything) return notAllowed("not_running", "nothing is capturing: there is nothing to abort");
  queue_running_ = false;
  holding_.reset();
  retake_.reset();
  paused_ = false;
  pause_after_take_ = false;
  resume_when_ended_ = false;
  if (current_) {
    sequencer_.requestStop(sequencer::StopRequest::Abort);  // it darkens once the exposure is over
  } else {
    setStateLocked(derivedIdleStateLocked());
    (void)rig_.light().safe();
  }
  publishQueueChangedLocked("aborted");
  spdlog::warn("capture aborted by request");
  return json{{"aborted", current_ ? json(current_->take_id) : json(nullptr)}};
}

// ---------------------------------------------------------------- take ended

void CaptureService::takeEnded(std::shared_ptr<TakeRun> run, const sequencer::TakeOutcome& outcome) {
  sequencer::TakeStatus st = outcome.status;
  std::optional<Error> error = outcome.error;
  // No other take can start before this one is finished here (current_ is
  // still set), so draining the writer waits for this take's frames only.
  writer_.drain();
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (run->storage_error && st == sequencer::TakeStatus::Complete) {
      // A shot that is not on disk is a shot lost: the take did not complete.
      st = sequencer::TakeStatus::Failed;
      error = run->storage_error;
    }
  }
  const std::string status = statusName(st);
  if (st == sequencer::TakeStatus::Interrupted || st == sequencer::TakeStatus::Aborted) {
    // The safe state (PROTOCOL.md): lights dark (done by the sequencer),
    // polarizer crossed.
    if (auto m = rig_.polarizer().moveTo(Polarization::Cross); !m)
      spdlog::warn("[{}] polarizer not set to its safe state: {}", run->take_id, m.error().message);
  }
  // Ground truth and other attachments first, then the final manifest.
  std::vector<drivers::Attachment> attachments;
  for (drivers::Camera* c : rig_.cameras())
    for (auto& a : c->takeAttachments()) attachments.push_back(std::move(a));
  if (attachment_source_)
    for (auto& a : attachment_source_()) attachments.push_back(std::move(a));
  for (const auto& a : attachments)
    if (auto as = run->recorder->addAttachment(a.relative_path, a.bytes); !as)
      spdlog::error("[{}] attachment {} not written: {}", run->take_id, a.relative_path, as.error().message);
  json timing = {{"planned_duration_ms", nsToMs(outcome.plan.duration_ns)},
                 {"actual_duration_ms", nsToMs(outcome.ended_ns - outcome.started_ns)},
                 {"started_ns", outcome.started_ns}, {"ended_ns", outcome.ended_ns},
                 {"shots_retaken", outcome.shots_retaken}};
  if (outcome.plan.duration_ns > 0)
    timing["actual_over_planned"] = static_cast<double>(outcome.ended_ns - outcome.started_ns) /
                                    static_cast<double>(outcome.plan.duration_ns);
  json fields = {{"timing", timing}};
  // The reconstruction's verdict replaces this when it ends (ReconstructionWorker).
  if (recon_ && st == sequencer::TakeStatus::Complete) fields["qc"] = {{"state", "pending"}};
  if (error)
    fields["error"] = {{"reason", error->reason}, {"message", error->message}, {"device", error->device}};
  Status fin = run->recorder->finish(status, fields);
  if (!fin) spdlog::error("[{}] final manifest not written: {}", run->take_id, fin.error().message);
  (void)store_.takeEnded(run->take_id, status);
  const json manifest = run->recorder->manifest();

  json result = {{"take_id", run->take_id}, {"status", status}, {"path", run->path.string()},
                 {"shots", manifest.value("shots", json::array()).size()},
                 {"qc", manifest.value("qc", json(nullptr))}};
  if (error) result["error"] = fields["error"];
  spdlog::info("[{}] take {}: {} shots stored, {:.1f} ms (planned {:.1f} ms){}", run->take_id, status,
               result["shots"].get<std::size_t>(), nsToMs(outcome.ended_ns - outcome.started_ns),
               nsToMs(outcome.plan.duration_ns), error ? ": " + error->message : "");

  std::vector<Answer> answers;
  {
    std::lock_guard<std::mutex> g(mutex_);
    const char* counter = st == sequencer::TakeStatus::Complete  ? "takes_complete"
                          : st == sequencer::TakeStatus::Failed  ? "takes_failed"
                          : st == sequencer::TakeStatus::Aborted ? "takes_aborted"
                                                                 : "takes_interrupted";
    counters_[counter] += 1;
    ended_[run->take_id] = result;
    ended_order_.push_back(run->take_id);
    while (ended_order_.size() > kEndedKept) {  // older takes answer from disk
      ended_.erase(ended_order_.front());
      ended_order_.pop_front();
    }
    auto [b, e] = waiters_.equal_range(run->take_id);
    for (auto it = b; it != e; ++it) answers.push_back(std::move(it->second.second));
    waiters_.erase(b, e);
    if (current_ == run) current_.reset();
    // An immediate pause retakes the expression only if the take really was
    // interrupted; one that completed (or failed) anyway needs no retake.
    if (retake_ && retake_for_ == run->take_id && st != sequencer::TakeStatus::Interrupted) {
      retake_.reset();
      retake_for_.clear();
    }
    // What the queue does after this take. A completed item was consumed
    // when its take started; a failed one goes back to the front, whole, so
    // queue.start retries it.
    const bool from_queue = !run->item.item_id.empty();
    if (from_queue && st == sequencer::TakeStatus::Failed) {
      queue_.push_front(run->item);
      queue_running_ = false;
      publishQueueChangedLocked("take_failed");
    }
    if (st == sequencer::TakeStatus::Aborted) queue_running_ = false;
    if (stop_queue_after_take_) {
      queue_running_ = false;
      stop_queue_after_take_ = false;
      publishQueueChangedLocked("stopped");
    }
    if (pause_after_take_) {
      pause_after_take_ = false;
      paused_ = true;
    }
    if (shutting_down_) paused_ = false;
    setStateLocked(paused_ ? RigState::Paused : derivedIdleStateLocked());
  }
  const std::string type = "take." + std::string(st == sequencer::TakeStatus::Complete ? "completed" : status);
  publish_(type, result);
  for (auto& a : answers) a(result);
  if (recon_ && st == sequencer::TakeStatus::Complete) recon_->submit(run->take_id, run->path);
  std::lock_guard<std::mutex> g(mutex_);
  if (resume_when_ended_ && paused_ && !shutting_down_) {
    resume_when_ended_ = false;
    if (auto r = resumeLocked(); !r)
      spdlog::error("resume after the interrupted take failed: {}", r.error().message);
  }
  advanceLocked();
}

RigState CaptureService::derivedIdleStateLocked() const {
  for (drivers::Device* d : rig_.all())
    if (d->state() == drivers::DeviceState::Fault || d->state() == drivers::DeviceState::Disconnected)
      return RigState::Fault;
  return RigState::Idle;
}

void CaptureService::setStateLocked(RigState s) {
  if (s == state_) return;
  const RigState old = state_;
  state_ = s;
  publish_("state.changed", {{"state", toString(s)}, {"previous", toString(old)}});
}

void CaptureService::advanceLocked() {
  if (shutting_down_ || !queue_running_ || current_ || paused_ || holding_) return;
  if (queue_.empty()) {
    queue_running_ = false;
    publishQueueChangedLocked("finished");
    setStateLocked(derivedIdleStateLocked());
    return;
  }
  if (!store_.current()) {
    queue_running_ = false;
    publishQueueChangedLocked("no_session");
    return;
  }
  QueueItem item = queue_.front();
  queue_.pop_front();
  if (item.hold) {
    holding_ = item;
    setStateLocked(RigState::Holding);
    publish_("queue.holding", {{"item_id", item.item_id}, {"expression", item.expression},
                               {"prompt", item.prompt}, {"protocol", item.protocol}});
    publishQueueChangedLocked("holding");
    return;
  }
  auto r = beginTakeLocked(item);
  if (!r) {
    queue_.push_front(item);
    queue_running_ = false;
    spdlog::error("queue stopped: item {} ({}) could not start: {}", item.item_id, item.expression, r.error().message);
    publish_("queue.changed", {{"reason", "start_failed"}, {"item_id", item.item_id},
                               {"error", {{"reason", r.error().reason}, {"message", r.error().message}, {"device", r.error().device}}}});
    setStateLocked(derivedIdleStateLocked());
    return;
  }
  publishQueueChangedLocked("started_item");
}

// ---------------------------------------------------------------------- queue

Result<CaptureService::QueueItem> CaptureService::parseItem(const json& item, const std::string& field) const {
  if (!item.is_object()) return paramError(field, "wrong_type", "\"" + field + "\" must be an object");
  QueueItem q;
  auto e = needName(item, "expression");
  if (!e) {
    Error err = std::move(e).error();
    err.field = field + ".expression";
    return err;
  }
  q.expression = e.value();
  auto p = protocolFor(item, field + ".protocol");
  if (!p) {
    Error err = std::move(p).error();
    err.field = field + ".protocol";
    return err;
  }
  q.protocol = p->name;
  auto hold = optBool(item, "hold", false);
  if (!hold) {
    Error err = std::move(hold).error();
    err.field = field + ".hold";
    return err;
  }
  q.hold = hold.value();
  auto prompt = optString(item, "prompt");
  if (!prompt) {
    Error err = std::move(prompt).error();
    err.field = field + ".prompt";
    return err;
  }
  q.prompt = prompt.value().value_or("");
  return q;
}

Result<json> CaptureService::queueAdd(const json& params) {
  if (!params.contains("items")) return missing("items");
  const json& items = params.at("items");
  if (!items.is_array() || items.empty()) return wrongType("items", "a non-empty list of items");
  std::vector<QueueItem> parsed;
  for (std::size_t i = 0; i < items.size(); ++i) {
    auto q = parseItem(items[i], "items[" + std::to_string(i) + "]");
    if (!q) return std::move(q).error();  // one bad item adds none
    parsed.push_back(q.value());
  }
  std::lock_guard<std::mutex> g(mutex_);
  std::size_t pos = queue_.size();
  if (params.contains("position") && !params.at("position").is_null()) {
    const json& p = params.at("position");
    if (p.is_string() && p.get<std::string>() == "back") pos = queue_.size();
    else if (p.is_string() && p.get<std::string>() == "front") pos = 0;
    else if (p.is_number_integer() && p.get<long long>() >= 0)
      pos = std::min<std::size_t>(static_cast<std::size_t>(p.get<long long>()), queue_.size());
    else return wrongType("position", "\"back\", \"front\" or an index >= 0");
  }
  json out = json::array();
  for (auto& q : parsed) {
    q.item_id = "q" + std::to_string(next_item_++);
    out.push_back(q.toJson());
  }
  queue_.insert(queue_.begin() + static_cast<std::ptrdiff_t>(pos), parsed.begin(), parsed.end());
  publishQueueChangedLocked("added");
  advanceLocked();
  return json{{"items", out}};
}

Result<json> CaptureService::queueList(const json&) const {
  std::lock_guard<std::mutex> g(mutex_);
  json items = json::array();
  for (const auto& q : queue_) items.push_back(q.toJson());
  json current = nullptr;
  if (holding_) current = holding_->toJson(), current["state"] = "holding";
  else if (current_ && !current_->item.item_id.empty())
    current = {{"item_id", current_->item.item_id}, {"expression", current_->expression},
               {"take_id", current_->take_id}, {"state", "capturing"}};
  return json{{"items", items}, {"running", queue_running_}, {"current", current}};
}

Result<json> CaptureService::queueRemove(const json& params) {
  auto id = needString(params, "item_id");
  if (!id) return std::move(id).error();
  std::lock_guard<std::mutex> g(mutex_);
  for (auto it = queue_.begin(); it != queue_.end(); ++it)
    if (it->item_id == id.value()) {
      queue_.erase(it);
      publishQueueChangedLocked("removed");
      return json{{"removed", id.value()}};
    }
  return makeError(ErrorCode::NotFound, "no_such_item", "no queued item \"" + id.value() + "\"");
}

Result<json> CaptureService::queueClear(const json&) {
  std::lock_guard<std::mutex> g(mutex_);
  const std::size_t n = queue_.size();
  queue_.clear();
  publishQueueChangedLocked("cleared");
  return json{{"removed", n}};
}

Result<json> CaptureService::queueStart(const json&) {
  std::lock_guard<std::mutex> g(mutex_);
  if (!store_.current()) return notAllowed("no_session", "open a session first (session.open)");
  if (queue_running_) return notAllowed("busy", "the queue is already running");
  if (current_) return notAllowed("busy", "a take is running; start the queue when it ends");
  if (paused_) return notAllowed("busy", "capture is paused: resume first");
  if (queue_.empty()) return notAllowed("queue_empty", "the queue is empty: add items first (queue.add)");
  queue_running_ = true;
  publishQueueChangedLocked("started");
  advanceLocked();
  return json{{"running", queue_running_}, {"state", toString(state_)}};
}

Result<json> CaptureService::queueContinue(const json&) {
  std::lock_guard<std::mutex> g(mutex_);
  if (!holding_) return notAllowed("not_holding", "the queue is not holding for a prompt");
  QueueItem item = *holding_;
  holding_.reset();
  auto r = beginTakeLocked(item);
  if (!r) {
    holding_ = item;
    return r;
  }
  publishQueueChangedLocked("continued");
  return json{{"take_id", r.value()["take_id"]}, {"item_id", item.item_id}};
}

Result<json> CaptureService::queueStop(const json&) {
  std::lock_guard<std::mutex> g(mutex_);
  if (!queue_running_) return notAllowed("not_running", "the queue is not running");
  if (holding_) {
    queue_.push_front(*holding_);
    holding_.reset();
    queue_running_ = false;
    setStateLocked(derivedIdleStateLocked());
    publishQueueChangedLocked("stopped");
  } else if (current_) {
    stop_queue_after_take_ = true;
  } else {
    queue_running_ = false;
    publishQueueChangedLocked("stopped");
  }
  return json{{"running", queue_running_}, {"stopping", stop_queue_after_take_}};
}

void CaptureService::publishQueueChangedLocked(const std::string& why) {
  json items = json::array();
  for (const auto& q : queue_) items.push_back(q.item_id);
  publish_("queue.changed", {{"reason", why}, {"items", items}, {"running", queue_running_}});
}

// ----------------------------------------------------------------------- lock

Result<json> CaptureService::lockAcquire(const json& params) {
  auto owner = needString(params, "owner");
  if (!owner) return std::move(owner).error();
  std::lock_guard<std::mutex> g(mutex_);
  if (lock_key_) {
    Error e = makeError(ErrorCode::Locked, "locked", "the rig is locked by \"" + lock_owner_ + "\"");
    return e;
  }
  lock_key_ = randomHex(16);
  lock_owner_ = owner.value();
  spdlog::info("lock acquired by {}", lock_owner_);
  publish_("lock.changed", {{"locked", true}, {"owner", lock_owner_}});
  return json{{"lock_key", *lock_key_}, {"owner", lock_owner_}};
}

Result<json> CaptureService::lockRelease(const json& params) {
  auto key = needString(params, "lock_key");
  if (!key) return std::move(key).error();
  std::lock_guard<std::mutex> g(mutex_);
  if (!lock_key_) return notAllowed("not_locked", "the rig is not locked");
  if (key.value() != *lock_key_) return makeError(ErrorCode::Locked, "locked", "that lock_key does not hold the lock");
  spdlog::info("lock released by {}", lock_owner_);
  lock_key_.reset();
  lock_owner_.clear();
  publish_("lock.changed", {{"locked", false}});
  return json{{"released", true}};
}

std::optional<Error> CaptureService::checkLock(const json& params) const {
  std::lock_guard<std::mutex> g(mutex_);
  if (!lock_key_) return std::nullopt;
  if (params.is_object() && params.contains("lock_key") && params.at("lock_key").is_string() &&
      params.at("lock_key").get<std::string>() == *lock_key_)
    return std::nullopt;
  return makeError(ErrorCode::Locked, "locked",
                   "the rig is locked by \"" + lock_owner_ + "\": pass its lock_key to change anything");
}

// ------------------------------------------------------------------------ sim

Result<json> CaptureService::simFault(const json& params) {
  auto id = needString(params, "device");
  if (!id) return std::move(id).error();
  auto fault = needString(params, "fault");
  if (!fault) return std::move(fault).error();
  auto count = optNumber(params, "count");
  if (!count) return std::move(count).error();
  const double c = count.value().value_or(1.0);
  if (c < 0 || c > 1e6 || c != static_cast<double>(static_cast<int>(c)))
    return paramError("count", "wrong_type", "\"count\" must be a whole number from 0 (0 disarms)");
  drivers::Device* d = rig_.find(id.value());
  if (!d) return makeError(ErrorCode::NotFound, "no_such_device", "no device \"" + id.value() + "\" on this rig");
  if (!d->isSimulated())
    return makeError(ErrorCode::NotFound, "no_such_device", "\"" + id.value() + "\" is not a simulated device");
  if (auto st = d->injectFault(fault.value(), static_cast<int>(c)); !st) {
    Error e = std::move(st).error();
    if (e.code == ErrorCode::InvalidParams) e.field = "fault";
    return e;
  }
  if (fault.value() == "reconnect" || fault.value() == "clear") (void)d->recover();
  return json{{"device", id.value()}, {"fault", fault.value()}, {"count", static_cast<int>(c)}};
}

void CaptureService::onDeviceState(const std::string& id, drivers::DeviceState state, const std::string& reason) {
  // Runs inside the device's call; only publish and post, never call back in.
  if (state == drivers::DeviceState::Ok)
    publish_("device.recovered", {{"device", id}});
  else if (state != drivers::DeviceState::Closed)
    publish_("device.fault", {{"device", id}, {"state", drivers::toString(state)},
                              {"reason", state == drivers::DeviceState::Disconnected ? "disconnected" : "fault"},
                              {"message", reason}});
  worker_.post([this] {
    std::lock_guard<std::mutex> g(mutex_);
    if (state_ == RigState::Idle || state_ == RigState::Fault) setStateLocked(derivedIdleStateLocked());
  });
}

void CaptureService::devicesProbe(const json& params, Answer answer) {
  if (!params.is_null() && !(params.is_object() && params.empty()))
    return answer(paramError("params", "unknown_field", "devices.probe takes no parameters"));
  if (!prober_) return answer(notAllowed("unsupported", "this daemon has no device prober"));
  {
    std::lock_guard<std::mutex> g(mutex_);
    probe_waiters_.push_back(std::move(answer));
    if (probe_waiters_.size() > 1) return;  // shares the probe in progress
  }
  probe_worker_.post([this] {
    json result;
    try {
      result = prober_();
    } catch (const std::exception& e) {
      result = {{"error", std::string("probe failed: ") + e.what()}};
    }
    std::vector<Answer> waiters;
    {
      std::lock_guard<std::mutex> g(mutex_);
      waiters.swap(probe_waiters_);
    }
    for (Answer& a : waiters) a(result);
  });
}

void CaptureService::shutdown(TimeNs deadline) {
  {
    std::lock_guard<std::mutex> g(mutex_);
    shutting_down_ = true;
    queue_running_ = false;
  }
  sequencer_.requestStop(sequencer::StopRequest::Interrupt);
  if (!sequencer_.waitIdle(deadline)) spdlog::error("shutdown: the take did not stop in time");
  // The take's end (manifest, truth) runs on the worker; let it finish.
  while (SteadyClock::instance().now() < deadline) {
    {
      std::lock_guard<std::mutex> g(mutex_);
      if (!current_) break;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  writer_.drain();
  worker_.stop();
  (void)rig_.light().safe();
}

}  // namespace polarig::daemon
