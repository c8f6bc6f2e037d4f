#include "capture_service.h"

#include <algorithm>
#include <random>
#include <sstream>

#include <spdlog/spdlog.h>

#include "params.h"
#include "polarig/geometry/calibration.h"

namespace polarig::daemon {

namespace fs = std::filesystem;

namespace {

Error notAllowed(const std::string& reason, const std::string& message) {
  return makeError(ErrorCode::NotAllowed, reason, message);
}

std::string statusName(sequencer::TakeStatus s) { return sequencer::toString(s); }

}  // namespace

struct CaptureService::TakeRun {
  std::string take_id;
  std::string expression;
  std::string protocol;
  QueueItem item;        // the queue item it came from (item_id empty: capture.start)
  fs::path path;
  std::mutex error_mutex;
  std::optional<Error> storage_error;  // under error_mutex: a shot whose frames could not be written
  int shots = 0;
  bool calibration = false;  // the protocol names a board: no maps to make
  std::atomic<int> stored{0};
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
                 // Against the deadline the trigger aimed for (re-timed from the previous trigger).
                 {"trigger_error_us", static_cast<double>(shot.trigger_ns - shot.trigger_deadline_ns) / 1e3},
                 // Against the take's plan: what the schedule lost up to this shot.
                 {"planned_trigger_ns", shot.planned_trigger_ns},
                 {"slip_us", static_cast<double>(shot.trigger_ns - shot.planned_trigger_ns) / 1e3},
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
          std::lock_guard<std::mutex> g(run->error_mutex);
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
      // No service lock on the writer threads: the counts are atomic.
      const int done = ++run->stored;
      svc->counters_.at("frames_written") += frames.size();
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
      publish_(std::move(publish)), commands_(kMaxCommandsWaiting, [this] {
        flow_.refreshSnapshot();
        refreshStatus();
      }) {
  for (const char* c : {"takes_complete", "takes_failed", "takes_aborted", "takes_interrupted",
                        "frames_written"})
    counters_.try_emplace(c);
  refreshSession();
  refreshStatus();
}

CaptureService::~CaptureService() {
  commands_.close();
  worker_.stop();
}

void CaptureService::run(Result<Command> command, Answer answer) {
  commands_.submit(std::move(command), std::move(answer));
}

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
  json status;
  std::shared_ptr<TakeRun> run;
  std::size_t snapshot_hash = 0;
  {
    std::lock_guard<std::mutex> g(status_mutex_);
    status = status_;
    run = status_run_;
    snapshot_hash = status_hash_;
  }
  if (run) status["take"]["shot"] = run->stored.load();
  json counters = json::object();
  for (const auto& [name, value] : counters_) counters[name] = value.load();
  const auto seq = sequencer_.counters();
  counters["frames_dropped"] = seq.frames_dropped;
  counters["frames_unexpected"] = seq.frames_unexpected;
  counters["shots_retaken"] = seq.shots_retaken;
  counters["probe_frames"] = seq.probe_frames;
  counters["frame_inbox_overflow"] = seq.inbox_overflow;
  counters["events_dropped"] = events_dropped_ ? events_dropped_() : 0;
  counters["frames_queued"] = writer_.queued();
  counters["frame_write_errors"] = writer_.writeErrors();
  counters["requests_refused"] = commands_.refused();
  if (recon_) {
    const json recon = recon_->counters();  // a range-for would not keep a temporary alive
    for (const auto& [k, v] : recon.items()) counters[k] = v;
  }
  // Derived from everything above, so it changes exactly when they do: the
  // hash of the snapshot (taken when it changed), then the live values. No
  // dump of the whole status per call: rig.status is polled at any rate.
  std::size_t uid = snapshot_hash;
  auto mix = [&uid](std::size_t h) { uid ^= h + 0x9e3779b97f4a7c15ULL + (uid << 6) + (uid >> 2); };
  mix(std::hash<std::int64_t>{}(status["take"].is_object() ? status["take"].value("shot", std::int64_t{-1}) : -1));
  for (const auto& [name, value] : counters.items()) {
    mix(std::hash<std::string_view>{}(name));
    mix(value.is_number_integer() ? std::hash<std::int64_t>{}(value.get<std::int64_t>())
                                  : std::hash<std::string>{}(value.dump()));
  }
  status["counters"] = std::move(counters);
  status["status_uid"] = std::to_string(uid);
  return status;
}

void CaptureService::refreshStatusLocked() {
  json session = nullptr;
  if (session_)
    session = {{"session_id", session_->session_id}, {"subject", session_->subject},
               {"path", session_->path.string()}, {"takes", session_->takes}};
  json take = nullptr;
  if (current_)
    take = {{"take_id", current_->take_id}, {"expression", current_->expression},
            {"shot", current_->stored.load()}, {"shots", current_->shots}};
  const json flow = flow_.snapshot();
  json status = {{"state", flow.at("state")}, {"session", session}, {"take", take}, {"queue", flow.at("queue")}};
  if (auto owner = lock_.owner()) status["lock"] = {{"owner", *owner}};
  const std::size_t hash = std::hash<std::string>{}(status.dump());
  std::lock_guard<std::mutex> g(status_mutex_);
  status_ = std::move(status);
  status_hash_ = hash;
  status_run_ = current_;
}

void CaptureService::refreshStatus() {
  std::lock_guard<std::mutex> g(mutex_);
  refreshStatusLocked();
}

void CaptureService::refreshSession() {
  std::optional<storage::SessionInfo> s = store_.current();  // the store's lock, not ours
  std::lock_guard<std::mutex> g(mutex_);
  session_ = std::move(s);
}

Result<Command> CaptureService::devicesList(const json&) {
  // describe() waits for a device call in progress: not on the I/O thread.
  return Command([this]() -> Result<json> {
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
          j["info"]["buffers_locked"] = pool->locked();
        }
      }
      list.push_back(std::move(j));
    }
    return json{{"devices", list}};
  });
}

Result<Command> CaptureService::devicesSet(const json& params) {
  auto id = needString(params, "id");
  if (!id) return std::move(id).error();
  drivers::Device* d = rig_.find(id.value());
  if (!d) return makeError(ErrorCode::NotFound, "no_such_device", "no device \"" + id.value() + "\" on this rig");
  // The busy check runs on the command thread, where takes start too, so
  // no take can start between the check and the device call.
  auto busy = [this]() -> std::optional<Error> {
    std::lock_guard<std::mutex> g(mutex_);
    if (current_ || sequencer_.busy())
      return notAllowed("busy", "a take is running: manual control waits until it ends");
    return std::nullopt;
  };
  if (d->kind() == drivers::DeviceKind::Light) {
    auto p = needString(params, "pattern");
    if (!p) return std::move(p).error();
    auto pattern = parsePattern(p.value(), static_cast<int>(rig_.leds().size()));
    if (!pattern) return std::move(pattern).error();
    return Command([this, d, busy, pattern = pattern.value()]() -> Result<json> {
      if (auto e = busy()) return *e;
      if (auto st = rig_.light().setPattern(pattern); !st) return std::move(st).error();
      return json{{"id", d->id()}, {"pattern", pattern.name()}};
    });
  }
  if (d->kind() == drivers::DeviceKind::Polarizer) {
    auto s = needString(params, "state");
    if (!s) return std::move(s).error();
    auto pol = parsePolarization(s.value());
    if (!pol) return paramError("state", "wrong_type", "\"state\" must be \"cross\" or \"parallel\"");
    return Command([this, d, busy, pol = *pol]() -> Result<json> {
      if (auto e = busy()) return *e;
      if (auto st = rig_.polarizer().moveTo(pol); !st) return std::move(st).error();
      return json{{"id", d->id()}, {"state", toString(pol)}};
    });
  }
  return paramError("id", "not_settable",
                    "devices.set controls lights (pattern) and the polarizer (state); \"" + d->id() +
                        "\" is a " + drivers::toString(d->kind()));
}

// ------------------------------------------------------------------- sessions

Result<Command> CaptureService::sessionOpen(const json& params) {
  auto subject = needName(params, "subject");
  if (!subject) return std::move(subject).error();
  auto op = optString(params, "operator");
  if (!op) return std::move(op).error();
  auto notes = optString(params, "notes");
  if (!notes) return std::move(notes).error();
  json meta = {{"operator", op.value().value_or("")}, {"notes", notes.value().value_or("")}};
  return Command([this, subject = subject.value(), meta]() -> Result<json> {
    auto s = store_.openSession(subject, meta);
    if (!s) return std::move(s).error();
    refreshSession();
    spdlog::info("session {} opened for {}", s->session_id, s->subject);
    publish_("session.opened", {{"session_id", s->session_id}, {"subject", s->subject}, {"path", s->path.string()}});
    return json{{"session_id", s->session_id}, {"path", s->path.string()}};
  });
}

Result<Command> CaptureService::sessionClose(const json&) {
  return Command([this]() -> Result<json> {
    if (!sessionOpen()) return notAllowed("no_session", "no session is open");
    if (auto e = flow_.refuseSessionClose()) return *e;
    auto s = store_.closeSession();
    refreshSession();
    if (!s) return std::move(s).error();
    spdlog::info("session {} closed after {} takes", s->session_id, s->takes);
    publish_("session.closed", {{"session_id", s->session_id}, {"takes", s->takes}});
    return json{{"session_id", s->session_id}, {"takes", s->takes}};
  });
}

Result<Command> CaptureService::sessionGet(const json& params) {
  auto id = optString(params, "session_id");
  if (!id) return std::move(id).error();
  return Command([this, id = id.value()]() -> Result<json> {
    if (!id && !store_.current()) return notAllowed("no_session", "no session is open; name one with session_id");
    auto m = store_.sessionManifest(id);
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
  });
}

Result<Command> CaptureService::sessionList(const json& params) {
  auto subject = optString(params, "subject");
  if (!subject) return std::move(subject).error();
  if (subject.value() && !isValidName(*subject.value()))
    return paramError("subject", "invalid_name", "\"subject\" is not a valid name");
  return Command([this, subject = subject.value()]() -> Result<json> {
    json list = json::array();
    for (const auto& s : store_.listSessions(subject))
      list.push_back({{"session_id", s.session_id}, {"subject", s.subject}, {"path", s.path.string()},
                      {"takes", s.takes}, {"closed", s.closed}});
    return json{{"sessions", list}};
  });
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

Result<json> CaptureService::startTake(const QueueItem& item) {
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
  if (protocol->board) {  // SESSION_FORMAT.md 1.1: a calibration take names its board
    const BoardSpec& b = *protocol->board;
    header.extra["board"] = {{"type", b.type}, {"squares_x", b.squares_x}, {"squares_y", b.squares_y},
                             {"square_m", b.square_m}, {"marker_m", b.marker_m}, {"dictionary", b.dictionary}};
  }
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
    // SESSION_FORMAT.md 1.1: a camera without lens distortion has no field.
    if (std::any_of(k.distortion.begin(), k.distortion.end(), [](double d) { return d != 0; }))
      header.cameras.back()["distortion"] = k.distortion;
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
  header.extra["provenance"] = {{"daemon", "polarigd " POLARIG_VERSION}, {"rig", config_.name},
                                {"config", config_.source}, {"sim", rig_.allSimulated()}};
  if (!calibration.is_null()) header.extra["calibration"] = calibration;
  auto recorder = store_.beginTake(header);
  refreshSession();  // its take count
  if (!recorder) return std::move(recorder).error();

  auto run = std::make_shared<TakeRun>();
  run->take_id = recorder.value()->takeId();
  run->path = recorder.value()->path();
  run->expression = expression;
  run->protocol = protocol->name;
  run->item = item;
  run->shots = static_cast<int>(protocol->shots.size());
  run->calibration = protocol->board.has_value();
  run->recorder = std::move(recorder).value();
  run->observer = std::make_unique<Observer>(*this, run);

  // current_ is set before the sequencer starts: a take that ends at once
  // (its preparation failing) ends through takeEnded, which clears it.
  {
    std::lock_guard<std::mutex> g(mutex_);
    current_ = run;
  }
  flow_.takeStarting(run->take_id, item);
  sequencer::TakeRequest req{run->take_id, protocol.value(), false};
  if (auto st = sequencer_.startTake(req, run->observer.get()); !st) {
    const json error = {{"reason", st.error().reason}, {"message", st.error().message}};
    (void)run->recorder->finish("failed", {{"error", error}});
    (void)store_.takeEnded(run->take_id, "failed");
    refreshSession();
    {
      std::lock_guard<std::mutex> g(mutex_);
      if (current_ == run) current_.reset();
    }
    flow_.takeNotStarted(run->take_id);
    publish_("take.failed", {{"take_id", run->take_id}, {"status", "failed"}, {"path", run->path.string()},
                             {"shots", 0}, {"error", error}});
    return std::move(st).error();
  }
  spdlog::info("[{}] take accepted ({}, {} shots) in {}", run->take_id, run->protocol, run->shots, run->path.string());
  return json{{"take_id", run->take_id}, {"path", run->path.string()}, {"shots", run->shots},
              {"planned_duration_ms", nsToMs(plan.duration_ns)}};
}

Result<Command> CaptureService::captureStart(const json& params) {
  auto expression = needName(params, "expression");
  if (!expression) return std::move(expression).error();
  auto protocol = protocolFor(params, "protocol");
  if (!protocol) return std::move(protocol).error();
  return Command([this, item = QueueItem{"", expression.value(), protocol->name, false, ""}]() -> Result<json> {
    if (auto e = flow_.refuseStart(sequencer_.busy())) return *e;
    return startTake(item);
  });
}

void CaptureService::recordQc(const std::string& take_id, const std::filesystem::path& take_dir, const json& qc) {
  if (auto st = store_.setTakeQc(take_dir, qc); !st)
    spdlog::error("[{}] qc not recorded in take.json: {}", take_id, st.error().message);
  results_.setQc(take_id, qc);
}

void CaptureService::captureWait(const json& params, Answer answer) {
  auto id = needString(params, "take_id");
  if (!id) return answer(std::move(id).error());
  auto timeout = optNumber(params, "timeout_s");
  if (!timeout) return answer(std::move(timeout).error());
  // Bounded so that the deadline in nanoseconds cannot overflow.
  if (timeout.value() && !(*timeout.value() >= 0 && *timeout.value() <= kMaxWaitSeconds))
    return answer(paramError("timeout_s", "wrong_type", "\"timeout_s\" must be from 0 to 1e9 seconds"));
  const double t = timeout.value().value_or(3600.0);
  // Looking a take up may read its manifest: on the command thread.
  auto shared = std::make_shared<Answer>(std::move(answer));
  run(Command([this, take_id = id.value(), t, shared]() -> Result<json> {
        Answer a = std::move(*shared);
        *shared = nullptr;
        waitForTake(take_id, t, std::move(a));
        return json();  // answered by waitForTake
      }),
      [shared](Result<json> r) {
        // Called once waitForTake has taken the answer (then *shared is
        // empty), or with the refusal when the command could not queue.
        if (*shared) (*shared)(std::move(r));
      });
}

void CaptureService::waitForTake(const std::string& take_id, double timeout_s, Answer answer) {
  std::unique_lock<std::mutex> lock(mutex_);
  if (json r = results_.find(take_id); !r.is_null()) {
    lock.unlock();
    return answer(r);
  }
  const bool running = current_ && current_->take_id == take_id;
  if (!running) {
    lock.unlock();
    // A take of an earlier daemon run: answer from its manifest on disk.
    auto path = store_.takePath(take_id);
    if (!path) return answer(makeError(ErrorCode::NotFound, "no_such_take", "no take \"" + take_id + "\""));
    auto text = readFile(path.value() / "take.json");
    if (!text) return answer(std::move(text).error());
    const json m = json::parse(text.value(), nullptr, false);
    if (m.is_discarded()) return answer(makeError(ErrorCode::Storage, "io_error", "take.json of " + take_id + " is unreadable"));
    const std::string status = m.value("status", "");
    if (status == "capturing")
      return answer(notAllowed("timeout", "take " + take_id + " is still being written"));
    json r = {{"take_id", take_id}, {"status", status}, {"path", path.value().string()},
              {"shots", m.value("shots", json::array()).size()}, {"qc", m.value("qc", json(nullptr))}};
    if (m.contains("error")) r["error"] = m.at("error");
    return answer(r);
  }
  const std::uint64_t key = results_.wait(take_id, std::move(answer));
  worker_.postAt(SteadyClock::instance().now() + static_cast<TimeNs>(timeout_s * 1e9), [this, take_id, key] {
    if (Answer a = results_.timedOut(take_id, key)) a(notAllowed("timeout", "take " + take_id + " has not ended yet"));
  });
}

Result<Command> CaptureService::capturePause(const json& params) {
  auto mode = optString(params, "mode");
  if (!mode) return std::move(mode).error();
  const std::string m = mode.value().value_or("deferred");
  if (m != "deferred" && m != "immediate")
    return paramError("mode", "wrong_type", "\"mode\" must be \"deferred\" or \"immediate\"");
  return Command([this, m]() -> Result<json> { return flow_.pause(m); });
}

Result<Command> CaptureService::captureResume(const json&) {
  return Command([this]() -> Result<json> { return flow_.resume(); });
}

Result<Command> CaptureService::captureAbort(const json&) {
  return Command([this]() -> Result<json> { return flow_.abort(); });
}

void CaptureService::darken() {
  if (auto st = rig_.light().safe(); !st) spdlog::warn("light not darkened: {}", st.error().message);
}

// ---------------------------------------------------------------- take ended

void CaptureService::takeEnded(std::shared_ptr<TakeRun> run, const sequencer::TakeOutcome& outcome) {
  sequencer::TakeStatus st = outcome.status;
  std::optional<Error> error = outcome.error;
  // No other take can start before this one is finished here (current_ is
  // still set), so draining the writer waits for this take's frames only.
  writer_.drain();
  {
    std::lock_guard<std::mutex> g(run->error_mutex);
    if (run->storage_error && st == sequencer::TakeStatus::Complete) {
      // A shot that is not on disk is a shot lost: the take did not complete.
      st = sequencer::TakeStatus::Failed;
      error = run->storage_error;
    }
  }
  std::string status = statusName(st);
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
  // A calibration take has no gradients to make maps of: it is solved by
  // `polarig calibrate`, so it is not queued (SESSION_FORMAT.md 1.1).
  const bool reconstruct = recon_ && st == sequencer::TakeStatus::Complete && !run->calibration;
  if (reconstruct)
    fields["qc"] = {{"state", "pending"}};
  else if (recon_ && st == sequencer::TakeStatus::Complete)
    fields["qc"] = {{"state", "skipped"}, {"reason", "calibration_take"}};
  if (error)
    fields["error"] = {{"reason", error->reason}, {"message", error->message}, {"device", error->device}};
  Status fin = run->recorder->finish(status, fields);
  if (!fin) spdlog::error("[{}] final manifest not written: {}", run->take_id, fin.error().message);
  const json manifest = run->recorder->manifest();
  if (manifest.value("status", status) != status) {
    // Storage failed the take (its final manifest could not be written as
    // it was): report what take.json and session.json say.
    status = manifest.value("status", status);
    st = sequencer::TakeStatus::Failed;
    fields["error"] = manifest.value("error", json::object());
    error = makeError(ErrorCode::Storage, fields["error"].value("reason", "io_error"),
                      fields["error"].value("message", ""));
  }
  (void)store_.takeEnded(run->take_id, status);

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
    counters_.at(counter) += 1;
    answers = results_.ended(run->take_id, result);  // with current_ reset below: one step
    if (current_ == run) current_.reset();
  }
  // The queue item, a pending pause or queue stop (the flow publishes its
  // state change, refreshing rig.status, before the take's event below).
  flow_.takeEnded(run->take_id, st);
  const std::string type = "take." + std::string(st == sequencer::TakeStatus::Complete ? "completed" : status);
  publish_(type, result);
  for (auto& a : answers) a(result);
  if (reconstruct) recon_->submit(run->take_id, run->path);
  // What runs next starts a take (devices, disk): on the command thread,
  // after any request already waiting there.
  commands_.post([this] {
    flow_.afterTake();
    flow_.refreshSnapshot();
    refreshStatus();
  });
}

bool CaptureService::devicesOk() const {
  for (drivers::Device* d : rig_.all())
    if (d->state() == drivers::DeviceState::Fault || d->state() == drivers::DeviceState::Disconnected)
      return false;
  return true;
}

bool CaptureService::sessionOpen() const {
  std::lock_guard<std::mutex> g(mutex_);
  return session_.has_value();
}

void CaptureService::publish(const std::string& type, json fields) {
  refreshStatus();  // before the event: a client told of the change sees it in rig.status
  publish_(type, std::move(fields));
}

// ---------------------------------------------------------------------- queue

Result<QueueItem> CaptureService::parseItem(const json& item, const std::string& field) const {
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

Result<Command> CaptureService::queueAdd(const json& params) {
  if (!params.contains("items")) return missing("items");
  const json& items = params.at("items");
  if (!items.is_array() || items.empty()) return wrongType("items", "a non-empty list of items");
  std::vector<QueueItem> parsed;
  for (std::size_t i = 0; i < items.size(); ++i) {
    auto q = parseItem(items[i], "items[" + std::to_string(i) + "]");
    if (!q) return std::move(q).error();  // one bad item adds none
    parsed.push_back(q.value());
  }
  // nullopt: the back (the index is clamped to the queue's length when it runs).
  std::optional<std::size_t> position;
  if (params.contains("position") && !params.at("position").is_null()) {
    const json& p = params.at("position");
    if (p.is_string() && p.get<std::string>() == "back") position.reset();
    else if (p.is_string() && p.get<std::string>() == "front") position = 0;
    else if (p.is_number_integer() && p.get<long long>() >= 0)
      position = static_cast<std::size_t>(p.get<long long>());
    else return wrongType("position", "\"back\", \"front\" or an index >= 0");
  }
  return Command([this, parsed = std::move(parsed), position]() mutable -> Result<json> {
    return flow_.queueAdd(std::move(parsed), position);
  });
}

Result<Command> CaptureService::queueList(const json&) {
  return Command([this]() -> Result<json> { return flow_.queueList(); });
}

Result<Command> CaptureService::queueRemove(const json& params) {
  auto id = needString(params, "item_id");
  if (!id) return std::move(id).error();
  return Command([this, id = id.value()]() -> Result<json> { return flow_.queueRemove(id); });
}

Result<Command> CaptureService::queueClear(const json&) {
  return Command([this]() -> Result<json> { return flow_.queueClear(); });
}

Result<Command> CaptureService::queueStart(const json&) {
  return Command([this]() -> Result<json> { return flow_.queueStart(); });
}

Result<Command> CaptureService::queueContinue(const json&) {
  return Command([this]() -> Result<json> { return flow_.queueContinue(); });
}

Result<Command> CaptureService::queueStop(const json&) {
  return Command([this]() -> Result<json> { return flow_.queueStop(); });
}

// ----------------------------------------------------------------------- lock

Result<json> CaptureService::lockAcquire(const json& params) {
  auto owner = needString(params, "owner");
  if (!owner) return std::move(owner).error();
  auto r = lock_.acquire(owner.value());
  if (!r) return r;
  refreshStatus();
  spdlog::info("lock acquired by {}", owner.value());
  publish_("lock.changed", {{"locked", true}, {"owner", owner.value()}});
  return r;
}

Result<json> CaptureService::lockRelease(const json& params) {
  auto key = needString(params, "lock_key");
  if (!key) return std::move(key).error();
  const std::optional<std::string> owner = lock_.owner();
  auto r = lock_.release(key.value());
  if (!r) return r;
  refreshStatus();
  spdlog::info("lock released by {}", owner.value_or("?"));
  publish_("lock.changed", {{"locked", false}});
  return r;
}

std::optional<Error> CaptureService::checkLock(const json& params) const { return lock_.check(params); }

// ------------------------------------------------------------------------ sim

Result<Command> CaptureService::simFault(const json& params) {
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
  // The fault name is checked by the device itself, under its call lock.
  return Command([d, fault = fault.value(), n = static_cast<int>(c)]() -> Result<json> {
    if (auto st = d->injectFault(fault, n); !st) {
      Error e = std::move(st).error();
      if (e.code == ErrorCode::InvalidParams) e.field = "fault";
      return e;
    }
    if (fault == "reconnect" || fault == "clear") (void)d->recover();
    return json{{"device", d->id()}, {"fault", fault}, {"count", n}};
  });
}

void CaptureService::onDeviceState(const std::string& id, drivers::DeviceState state, const std::string& reason) {
  // Runs inside the device's call; only publish and post, never call back in.
  if (state == drivers::DeviceState::Ok)
    publish_("device.recovered", {{"device", id}});
  else if (state != drivers::DeviceState::Closed)
    publish_("device.fault", {{"device", id}, {"state", drivers::toString(state)},
                              {"reason", state == drivers::DeviceState::Disconnected ? "disconnected" : "fault"},
                              {"message", reason}});
  worker_.post([this] { flow_.devicesChanged(); });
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
  flow_.shutdown();
  // Requests already queued run (and see the flow stopping); later ones are refused.
  commands_.close();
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
