#include "polarig/sequencer/sequencer.h"

#include <pthread.h>
#include <sched.h>

#include <algorithm>
#include <cstring>
#include <deque>
#include <functional>
#include <utility>

#include <spdlog/spdlog.h>

namespace polarig::sequencer {

std::string toString(TakeStatus s) {
  switch (s) {
    case TakeStatus::Complete: return "complete";
    case TakeStatus::Failed: return "failed";
    case TakeStatus::Aborted: return "aborted";
    case TakeStatus::Interrupted: return "interrupted";
  }
  return "failed";
}

namespace {

class NullObserver final : public TakeObserver {
 public:
  void onTakeStarted(const Plan&, TimeNs) override {}
  void onShotCaptured(ShotCapture&&) override {}
  void onShotFailed(int, int, const Error&) override {}
  void onTakeEnded(const TakeOutcome&) override {}
};

std::string shotName(const ShotSpec& spec, int index) {
  return "shot " + std::to_string(index) + " (" + spec.pattern.name() + "/" +
         toString(spec.polarization) + ")";
}

// A device error as the take reports it: always naming the device.
Error fromDevice(const drivers::Device& device, Error e) {
  if (e.device.empty()) e.device = device.id();
  if (e.reason.empty()) e.reason = "device_error";
  return e;
}

}  // namespace

struct Sequencer::Impl {
  Impl(drivers::Rig& r, Clock& c, SequencerOptions o);

  // What wakes a wait besides its own condition.
  enum class StopMask {
    Any,        // every stop request (setup and trigger waits)
    Immediate,  // Abort and Interrupt only (frame collection: AfterShot lets it finish)
    None,       // nothing (the short collection after a stop)
  };
  enum class Wake { Ready, Deadline, Stop };

  // Per camera, fixed for a take (from its model, read before the burst).
  struct CameraTiming {
    drivers::Camera* camera = nullptr;
    TimeNs window_ns = 0;    // trigger .. trigger + this holds the frame's timestamp
    TimeNs readout_ns = 0;   // trigger .. trigger + this: frame expected in host memory
    TimeNs timeout_ns = 0;   // how long after that the frame may still come
  };

  struct Work {
    PlannedShot shot;
    int attempt = 0;
    std::optional<TimeNs> planned_offset_ns;  // set for the plan's own first attempts
  };

  // A shot whose trigger has fired and whose frames are being collected.
  struct InFlight {
    Work work;
    TimeNs deadline_ns = 0;        // when the trigger should have fired
    TimeNs trigger_ns = 0;         // when it fired
    TimeNs exposure_end_ns = 0;    // latest camera exposure end
    TimeNs readout_end_ns = 0;     // latest expected frame arrival
    TimeNs collect_deadline_ns = 0;
    std::vector<drivers::Frame> frames;  // rig camera order
    nlohmann::json readback = nlohmann::json::object();
    std::vector<char> have;
    std::optional<Error> error;
    bool retryable = true;
    bool discard = false;  // superseded by a take restart: frames are dropped quietly

    bool complete() const {
      return std::all_of(have.begin(), have.end(), [](char h) { return h != 0; });
    }
  };

  // State of the take in progress; touched only by the take thread.
  struct Take {
    TakeRequest request;
    TakeObserver* observer = nullptr;
    Latencies lat;
    Plan plan;
    std::vector<CameraTiming> cams;
    std::deque<Work> queue;
    std::deque<InFlight> inflight;
    std::optional<Polarization> polarizer;  // known position; nullopt forces a move
    std::optional<TimeNs> last_trigger_ns;
    TimeNs started_ns = 0;
    int retries = 0;
    int take_attempt = 0;
    std::optional<Error> failure;  // ends the take Failed
    std::vector<char> captured;    // per protocol index
    std::vector<double> trigger_error_us;
    std::vector<TimeNs> planned_offset_ns;  // per protocol index: the plan's trigger offset
    std::optional<TimeNs> first_trigger_ns;  // of this take attempt, for the spread bound
    bool light_table = false;      // the light runs the take's table
    std::vector<std::size_t> table_entry;    // protocol index -> table entry (plan order)
    std::optional<std::size_t> armed_entry;  // what the next pulse shows; nullopt: unknown
    std::vector<std::string> exposure_inputs;  // the trigger's exposure-active lines
  };

  // --- the one place the sequencer blocks -------------------------------
  Wake waitFor(TimeNs deadline, const std::function<bool()>& ready, const char* what,
               StopMask mask, TimeNs poll_ns = 0);
  bool stopHits(StopMask mask) const;  // mutex held
  StopRequest stopKind() const;

  // --- frames -----------------------------------------------------------
  void onFrame(drivers::Frame&& frame);
  void drain(Take& t);
  void match(Take& t, drivers::Frame&& frame);
  void failFrame(Take& t, InFlight& s, std::size_t cam, const char* reason, const char* what);

  // --- the take ---------------------------------------------------------
  void runTake(Take& t);
  bool prepare(Take& t);
  bool checkDevices(Take& t);
  enum class Shoot { Fired, Failed, Stopped };
  Shoot shoot(Take& t, const Work& w);
  bool prepareLightTable(Take& t);
  std::optional<Error> readBack(Take& t, InFlight& s);
  void checkSchedule(Take& t, const InFlight& s);
  enum class Collect { Normal, Brief };
  void collectFront(Take& t, Collect mode);
  void collectArrived(Take& t);
  void finalize(Take& t, InFlight&& s);
  void shotFailed(Take& t, const Work& w, Error e, bool retryable);
  bool retryable(const Error& e);
  void restartTake(Take& t);
  void endTake(Take& t);
  void raisePriority();  // on the take thread

  drivers::Rig& rig;
  Clock& clock;
  SequencerOptions options;
  std::vector<drivers::Camera*> cameras;  // rig order
  std::vector<drivers::Device*> devices;
  NullObserver null_observer;

  // Shared between threads, under mutex (cv wakes waits on frames and stops).
  mutable PiMutex mutex;  // the frame inbox and take state: shared with delivery threads
  std::condition_variable_any cv;
  bool started = false;
  bool accepting = false;  // a take collects frames
  StopRequest stop = StopRequest::None;
  std::vector<drivers::Frame> inbox;  // bounded by options.frame_inbox
  std::atomic<bool> busy{false};
  bool probing = false;                  // checkTrigger() is waiting for frames
  std::vector<std::optional<TimeNs>> probe_seen;  // per camera: exposure start

  std::mutex control_mutex;  // serialises start/startTake/shutdown
  std::thread thread;

  std::atomic<std::uint64_t> frames_dropped{0};
  std::atomic<std::uint64_t> frames_unexpected{0};
  std::atomic<std::uint64_t> inbox_overflow{0};  // also counted as dropped by the shot that misses it
  std::atomic<std::uint64_t> shots_retaken{0};
  std::atomic<std::uint64_t> probe_frames{0};
  mutable PiMutex counters_mutex;  // rig.status reads these on the I/O thread, at any rate
  std::vector<double> last_trigger_error_us;

  std::vector<drivers::Frame> drained;  // take thread's side of the inbox swap
  bool warned_priority = false;          // take threads run one at a time
};

Sequencer::Impl::Impl(drivers::Rig& r, Clock& c, SequencerOptions o)
    : rig(r), clock(c), options(o), cameras(r.cameras()), devices(r.all()) {
  options.frame_inbox = std::max<std::size_t>(options.frame_inbox, 1);
  // Both sides of the swap keep their capacity, so frames never allocate.
  inbox.reserve(options.frame_inbox);
  drained.reserve(options.frame_inbox);
}

// ---------------------------------------------------------------------------
// Waiting

bool Sequencer::Impl::stopHits(StopMask mask) const {
  switch (mask) {
    case StopMask::Any: return stop != StopRequest::None;
    case StopMask::Immediate: return stop == StopRequest::Abort || stop == StopRequest::Interrupt;
    case StopMask::None: return false;
  }
  return false;
}

StopRequest Sequencer::Impl::stopKind() const {
  std::lock_guard lock(mutex);
  return stop;
}

// Blocks until `ready`, `deadline` (clock time) or a stop request in `mask`.
// An empty `ready` waits for the deadline itself, precisely (see below).
// With poll_ns == 0, `ready` runs with
// `mutex` held, woken by frame arrivals; it must only look at the inbox. With
// poll_ns > 0 it runs unlocked every poll_ns, so it may talk to a device
// without stalling the cameras' sinks.
Sequencer::Impl::Wake Sequencer::Impl::waitFor(TimeNs deadline, const std::function<bool()>& ready,
                                               const char* what, StopMask mask, TimeNs poll_ns) {
  if (!ready) {
    // A pure deadline (setup, trigger): sleep until spin_lead before it, then
    // wait in slices short enough that the clock spins them, so a late
    // wake-up from the sleep costs nothing.
    constexpr TimeNs kSpinSlice = 50 * kMicrosecond;
    std::unique_lock lock(mutex);
    const auto stopped = [&] { return stopHits(mask); };
    TimeNs now = clock.now();
    if (deadline - now > options.spin_lead_ns &&
        clock.waitUntil(lock, cv, deadline - options.spin_lead_ns, stopped)) {
      return Wake::Stop;
    }
    while ((now = clock.now()) < deadline) {
      if (clock.waitUntil(lock, cv, std::min(deadline, now + kSpinSlice), stopped)) return Wake::Stop;
    }
    return stopped() ? Wake::Stop : Wake::Deadline;
  }
  if (poll_ns <= 0) {
    std::unique_lock lock(mutex);
    bool stopped = false;
    const bool done = clock.waitUntil(lock, cv, deadline, [&] {
      if (stopHits(mask)) {
        stopped = true;
        return true;
      }
      return ready();
    });
    if (stopped) return Wake::Stop;
    if (done) return Wake::Ready;
    spdlog::trace("sequencer: deadline reached waiting for {}", what);
    return Wake::Deadline;
  }
  for (;;) {
    {
      std::lock_guard lock(mutex);
      if (stopHits(mask)) return Wake::Stop;
    }
    if (ready()) return Wake::Ready;
    const TimeNs now = clock.now();
    if (now >= deadline) {
      spdlog::trace("sequencer: deadline reached waiting for {}", what);
      return Wake::Deadline;
    }
    std::unique_lock lock(mutex);
    clock.waitUntil(lock, cv, std::min(deadline, now + poll_ns), [&] { return stopHits(mask); });
  }
}

// ---------------------------------------------------------------------------
// Frames

void Sequencer::Impl::onFrame(drivers::Frame&& frame) {
  drivers::Frame rejected;  // released after the lock
  {
    std::lock_guard lock(mutex);
    if (probing) {
      probe_frames.fetch_add(1);
      for (std::size_t c = 0; c < cameras.size(); ++c)
        if (cameras[c]->id() == frame.camera && !probe_seen[c]) probe_seen[c] = frame.timestamp_ns;
      rejected = std::move(frame);
      cv.notify_all();
    } else if (!accepting) {
      frames_unexpected.fetch_add(1);
      rejected = std::move(frame);
    } else if (inbox.size() >= options.frame_inbox) {
      inbox_overflow.fetch_add(1);
      rejected = std::move(frame);
    } else {
      inbox.push_back(std::move(frame));
      cv.notify_all();
    }
  }
}

void Sequencer::Impl::drain(Take& t) {
  {
    std::lock_guard lock(mutex);
    if (inbox.empty()) return;
    std::swap(inbox, drained);
  }
  for (drivers::Frame& frame : drained) match(t, std::move(frame));
  drained.clear();
}

void Sequencer::Impl::failFrame(Take& t, InFlight& s, std::size_t cam, const char* reason,
                                const char* what) {
  (void)t;
  frames_dropped.fetch_add(1);
  if (s.error) return;  // the first failure names the shot's cause
  drivers::Camera& camera = *cameras[cam];
  // A camera that lost its link mid-take shows it only by sending nothing:
  // ask it, so the take fails at once instead of re-shooting into the void.
  // (checkLink() asks the camera now: its watchdog may not have run yet.)
  if (camera.state() == drivers::DeviceState::Disconnected || !camera.checkLink()) {
    s.error = deviceError(camera.id(), "disconnected",
                          "Camera " + camera.id() + " is disconnected; reconnect it.");
    s.retryable = false;
    return;
  }
  s.error = deviceError(camera.id(), reason,
                        "Camera " + camera.id() + " " + what + " for " +
                            shotName(s.work.shot.spec, s.work.shot.index) + ".");
}

// Matches one frame to an in-flight shot by its camera and timestamp. A
// camera delivers in order, so a frame for a later shot proves that the
// earlier shots still waiting for this camera lost theirs.
void Sequencer::Impl::match(Take& t, drivers::Frame&& frame) {
  std::size_t cam = cameras.size();
  for (std::size_t c = 0; c < cameras.size(); ++c) {
    if (cameras[c]->id() == frame.camera) {
      cam = c;
      break;
    }
  }
  if (cam == cameras.size()) {
    frames_unexpected.fetch_add(1);
    return;
  }
  const TimeNs ts = frame.timestamp_ns;
  for (std::size_t i = 0; i < t.inflight.size(); ++i) {
    InFlight& s = t.inflight[i];
    if (s.have[cam]) continue;
    if (ts < s.trigger_ns || ts > s.trigger_ns + t.cams[cam].window_ns) continue;
    for (std::size_t j = 0; j < i; ++j) {
      InFlight& older = t.inflight[j];
      if (!older.have[cam]) {
        older.have[cam] = 1;  // accounted for: lost
        failFrame(t, older, cam, "frame_dropped", "delivered no frame");
      }
    }
    s.have[cam] = 1;
    if (frame.status != drivers::FrameStatus::Ok) {
      failFrame(t, s, cam, "frame_corrupt", "delivered a corrupt frame");
    } else {
      s.frames[cam] = std::move(frame);
    }
    return;
  }
  // Past the window of the oldest shot still waiting for this camera and
  // before the next trigger: that shot's frame, exposed too late.
  for (std::size_t i = 0; i < t.inflight.size(); ++i) {
    InFlight& s = t.inflight[i];
    if (s.have[cam]) continue;
    const bool before_next = i + 1 == t.inflight.size() || ts < t.inflight[i + 1].trigger_ns;
    if (ts > s.trigger_ns + t.cams[cam].window_ns && before_next) {
      s.have[cam] = 1;
      failFrame(t, s, cam, "frame_late", "exposed late");
      return;
    }
    break;
  }
  frames_unexpected.fetch_add(1);
}

// ---------------------------------------------------------------------------
// The take

bool Sequencer::Impl::checkDevices(Take& t) {
  for (drivers::Device* device : devices) {
    switch (device->state()) {
      case drivers::DeviceState::Ok: break;
      case drivers::DeviceState::Disconnected:
        t.failure = deviceError(device->id(), "disconnected",
                                toString(device->kind()) + " " + device->id() +
                                    " is disconnected; reconnect it.");
        return false;
      case drivers::DeviceState::Closed:
        t.failure = deviceError(device->id(), "not_open",
                                toString(device->kind()) + " " + device->id() + " is not open.");
        return false;
      case drivers::DeviceState::Fault: {
        // A failed command left it in Fault; recover() is the one way out.
        Status st = device->recover();
        if (!st) {
          t.failure = fromDevice(*device, std::move(st).error());
          return false;
        }
        break;
      }
    }
  }
  return true;
}

bool Sequencer::Impl::prepare(Take& t) {
  t.lat = latenciesOf(rig);
  t.cams.clear();
  for (drivers::Camera* camera : cameras) {
    const drivers::CameraModel m = camera->model();
    CameraTiming ct;
    ct.camera = camera;
    ct.window_ns = t.lat.trigger_jitter_ns + m.trigger_to_exposure_ns + m.exposure_ns +
                   options.timestamp_tolerance_ns;
    ct.readout_ns = t.lat.trigger_jitter_ns + m.trigger_to_exposure_ns + m.exposure_ns + m.readout_ns;
    ct.timeout_ns = camera->timing().timeout_ns > 0 ? camera->timing().timeout_ns
                                                    : options.frame_timeout_ns;
    t.cams.push_back(ct);
  }
  const Polarization current = rig.polarizer().commanded();
  t.plan = makePlan(t.request.protocol, t.lat, current, t.request.keep_order);
  t.captured.assign(t.request.protocol.shots.size(), 0);
  t.trigger_error_us.reserve(t.request.protocol.shots.size() *
                             static_cast<std::size_t>(1 + std::max(0, options.max_retries)));
  t.planned_offset_ns.assign(t.request.protocol.shots.size(), 0);
  for (const PlannedShot& shot : t.plan.shots) {
    t.queue.push_back({shot, 0, shot.trigger_offset_ns});
    t.planned_offset_ns[static_cast<std::size_t>(shot.index)] = shot.trigger_offset_ns;
  }

  if (!checkDevices(t)) return false;
  if (!prepareLightTable(t)) return false;
  t.exposure_inputs.clear();
  {
    const nlohmann::json desc = rig.trigger().describe();
    const nlohmann::json inputs = desc.value("info", nlohmann::json::object()).value("exposure_inputs", nlohmann::json::array());
    for (const nlohmann::json& in : inputs)
      if (in.is_object() && in.contains("name")) t.exposure_inputs.push_back(in.at("name").get<std::string>());
  }
  // Heavy per-take work (a sim camera renders its patterns) happens here,
  // before the timed burst.
  drivers::TakeContext ctx;
  for (const ShotSpec& spec : t.request.protocol.shots) ctx.patterns.push_back(spec.pattern);
  ctx.leds = rig.leds();
  ctx.board = t.request.protocol.board;
  for (drivers::Camera* camera : cameras) {
    Status st = camera->prepareTake(ctx);
    if (!st) {
      t.failure = fromDevice(*camera, std::move(st).error());
      return false;
    }
  }
  // Start from the commanded state only if the polarizer confirms it.
  // A read that fails for any reason but a lost link leaves the position
  // unknown: the first shot then moves the polarizer and waits for its
  // read-back, which is retried like any shot.
  Result<drivers::PolarizerReading> reading = rig.polarizer().read();
  if (!reading) {
    Error e = fromDevice(rig.polarizer(), std::move(reading).error());
    if (!retryable(e)) {
      t.failure = std::move(e);
      return false;
    }
    spdlog::warn("sequencer: take {}: polarizer read-back before the first shot failed ({}); "
                 "its position is unknown, the first shot moves it",
                 t.request.take_id, e.message);
    return true;
  }
  if (reading->in_position && reading->target == current) t.polarizer = current;
  return true;
}

// Uploads the take's patterns as the controller's table, in the order the
// plan shoots them, so that the controller's own advance after each pulse
// shows the next planned shot (re-shoots and re-plans re-arm the entry).
bool Sequencer::Impl::prepareLightTable(Take& t) {
  t.light_table = false;
  t.armed_entry.reset();
  if (!options.light_table) return true;
  drivers::Light& light = rig.light();
  if (!light.canSequence()) {
    t.failure = makeError(ErrorCode::NotAllowed, "unsupported",
                          "sequencer.light_table is on but light " + light.id() + " (" + light.backendName() +
                              ") cannot sequence a pattern table");
    return false;
  }
  std::vector<Pattern> table;
  t.table_entry.assign(t.request.protocol.shots.size(), 0);
  for (const PlannedShot& shot : t.plan.shots) {
    t.table_entry[static_cast<std::size_t>(shot.index)] = table.size();
    table.push_back(shot.spec.pattern);
  }
  if (Status st = light.uploadTable(table); !st) {
    t.failure = fromDevice(light, std::move(st).error());
    return false;
  }
  t.light_table = true;
  t.armed_entry = 0;
  return true;
}

// After a pulse: which table entry was live, and the cameras' exposure-active
// edges. An error fails the shot (retryable).
std::optional<Error> Sequencer::Impl::readBack(Take& t, InFlight& s) {
  const int index = s.work.shot.index;
  if (t.light_table) {
    drivers::Light& light = rig.light();
    Result<std::size_t> live = light.liveEntry();
    t.armed_entry.reset();
    if (!live) return fromDevice(light, std::move(live).error());
    s.readback["light_entry"] = *live;
    const std::size_t entries = t.table_entry.size();
    t.armed_entry = (*live + 1) % entries;  // the controller advances after each pulse
    const std::size_t want = t.table_entry[static_cast<std::size_t>(index)];
    if (*live != want)
      return deviceError(light.id(), "light_mismatch",
                         "Light " + light.id() + " showed table entry " + std::to_string(*live) + " for " +
                             shotName(s.work.shot.spec, index) + " (entry " + std::to_string(want) + ").");
  }
  if (!t.exposure_inputs.empty()) {
    drivers::TriggerOutput& trigger = rig.trigger();
    Result<std::vector<drivers::ExposureEdge>> edges = trigger.exposureEdges(s.trigger_ns, s.exposure_end_ns);
    if (!edges) return fromDevice(trigger, std::move(edges).error());
    nlohmann::json list = nlohmann::json::array();
    std::vector<std::string> missing = t.exposure_inputs;
    for (const drivers::ExposureEdge& e : *edges) {
      list.push_back({{"line", e.line}, {"offset_us", static_cast<double>(e.rising_ns - s.trigger_ns) / 1e3}});
      missing.erase(std::remove(missing.begin(), missing.end(), e.line), missing.end());
    }
    s.readback["exposure_edges"] = list;
    if (!missing.empty())
      return deviceError(trigger.id(), "no_exposure",
                         "No exposure-active edge from " + missing.front() + " for " +
                             shotName(s.work.shot.spec, index) + ": that camera did not expose.");
  }
  return std::nullopt;
}

Sequencer::Impl::Shoot Sequencer::Impl::shoot(Take& t, const Work& w) {
  const ShotSpec& spec = w.shot.spec;
  const bool moves = !t.polarizer || *t.polarizer != spec.polarization;
  // Re-timed from the last actual trigger by the planner's own rules.
  const StepTiming step = stepTiming(t.lat, t.last_trigger_ns ? &w.shot : nullptr,
                                     t.last_trigger_ns.value_or(0), moves, t.started_ns);
  if (waitFor(step.setup_ns, {}, "shot setup", StopMask::Any) == Wake::Stop) return Shoot::Stopped;

  drivers::Light& light = rig.light();
  // A sequenced light already shows this shot's entry unless the previous
  // pulse went wrong or this is a re-shoot: then it is re-armed.
  const std::size_t entry = t.light_table ? t.table_entry[static_cast<std::size_t>(w.shot.index)] : 0;
  const bool light_ready = t.light_table && t.armed_entry == entry;
  Status st = light_ready       ? Status{}
              : t.light_table ? light.selectEntry(entry)
                              : light.setPattern(spec.pattern);
  if (t.light_table && !light_ready && st) t.armed_entry = entry;
  if (!st) {
    Error e = fromDevice(light, std::move(st).error());
    const bool again = retryable(e);
    shotFailed(t, w, std::move(e), again);
    return Shoot::Failed;
  }
  // Settling counts from when the command was accepted.
  TimeNs ready_ns = clock.now() + t.lat.light_settle_ns;
  if (moves) {
    drivers::Polarizer& polarizer = rig.polarizer();
    t.polarizer.reset();  // unknown until it reports in position
    st = polarizer.moveTo(spec.polarization);
    if (!st) {
      Error e = fromDevice(polarizer, std::move(st).error());
      const bool again = retryable(e);
      shotFailed(t, w, std::move(e), again);
      return Shoot::Failed;
    }
    const TimeNs moved_ns = clock.now();
    ready_ns = std::max(ready_ns, moved_ns + t.lat.polarizer_switch_ns);
    // The trigger waits for the nominal switch time anyway, so polling
    // starts there (no reads, no spinning while it moves).
    if (waitFor(moved_ns + t.lat.polarizer_switch_ns, {}, "polarizer switch", StopMask::Any) ==
        Wake::Stop) {
      return Shoot::Stopped;
    }
    std::optional<Error> read_error;
    const Wake wake = waitFor(
        moved_ns + t.lat.polarizer_switch_ns + polarizer.timing().timeout_ns,
        [&] {
          Result<drivers::PolarizerReading> r = polarizer.read();
          if (!r) {
            read_error = std::move(r).error();
            return true;
          }
          return r->in_position && r->target == spec.polarization;
        },
        "polarizer in position", StopMask::Any, options.poll_interval_ns);
    if (wake == Wake::Stop) return Shoot::Stopped;
    if (read_error) {
      Error e = fromDevice(polarizer, std::move(*read_error));
      const bool again = retryable(e);
      shotFailed(t, w, std::move(e), again);
      return Shoot::Failed;
    }
    if (wake == Wake::Deadline) {
      shotFailed(t, w,
                 deviceError(polarizer.id(), "not_in_position",
                             "Polarizer " + polarizer.id() + " did not reach " +
                                 toString(spec.polarization) + " in time; check it for a jam."),
                 true);
      return Shoot::Failed;
    }
    t.polarizer = spec.polarization;
  }

  InFlight s;
  s.work = w;
  s.deadline_ns = std::max(step.trigger_ns, ready_ns - t.lat.trigger_to_exposure_ns);
  s.frames.resize(cameras.size());
  s.have.assign(cameras.size(), 0);
  if (waitFor(s.deadline_ns, {}, "trigger deadline", StopMask::Any) == Wake::Stop) {
    return Shoot::Stopped;
  }
  drivers::TriggerOutput& trigger = rig.trigger();
  Result<TimeNs> fired = trigger.fire();
  if (!fired) {
    // A pulse may have gone out even so (a strobe whose answer was lost):
    // what a sequenced light shows next is unknown until re-armed.
    t.armed_entry.reset();
    // The error may name a camera (a software trigger whose camera is gone).
    Error e = fromDevice(trigger, std::move(fired).error());
    const bool again = retryable(e);
    shotFailed(t, w, std::move(e), again);
    return Shoot::Failed;
  }
  s.trigger_ns = *fired;
  t.last_trigger_ns = s.trigger_ns;
  t.trigger_error_us.push_back(static_cast<double>(s.trigger_ns - s.deadline_ns) / 1e3);
  TimeNs last_deadline = s.trigger_ns;
  for (const CameraTiming& ct : t.cams) {
    s.exposure_end_ns = std::max(s.exposure_end_ns,
                                 s.trigger_ns + ct.window_ns - options.timestamp_tolerance_ns);
    s.readout_end_ns = std::max(s.readout_end_ns, s.trigger_ns + ct.readout_ns);
    last_deadline = std::max(last_deadline, s.trigger_ns + ct.readout_ns + ct.timeout_ns);
  }
  s.collect_deadline_ns = last_deadline;
  if (std::optional<Error> e = readBack(t, s)) {
    s.retryable = retryable(*e);
    s.error = std::move(*e);  // reported when the shot is collected, its frames discarded
  } else {
    checkSchedule(t, s);
  }
  t.inflight.push_back(std::move(s));
  return Shoot::Fired;
}

// After a pulse: whether the take still keeps its schedule. Sets t.failure
// when not; this shot's frames are then collected briefly and the take ends.
void Sequencer::Impl::checkSchedule(Take& t, const InFlight& s) {
  if (!t.first_trigger_ns) t.first_trigger_ns = s.trigger_ns;
  char why[200] = "";
  const TimeNs planned = t.started_ns + t.planned_offset_ns[static_cast<std::size_t>(s.work.shot.index)];
  const TimeNs slip = s.trigger_ns - planned;
  const TimeNs planned_span = t.plan.shots.back().trigger_offset_ns - t.plan.shots.front().trigger_offset_ns;
  const TimeNs span = s.trigger_ns - *t.first_trigger_ns;
  if (options.max_shot_slip_ns > 0 && slip > options.max_shot_slip_ns) {
    std::snprintf(why, sizeof why, "%s fired %.1f ms later than planned (limit %.1f ms)",
                  shotName(s.work.shot.spec, s.work.shot.index).c_str(), nsToMs(slip),
                  nsToMs(options.max_shot_slip_ns));
  } else if (options.max_take_spread_factor > 0 && planned_span > 0 &&
             static_cast<double>(span) > options.max_take_spread_factor * static_cast<double>(planned_span)) {
    std::snprintf(why, sizeof why, "its triggers span %.1f ms, %.1fx the plan's %.1f ms (limit %.1fx)", nsToMs(span),
                  static_cast<double>(span) / static_cast<double>(planned_span), nsToMs(planned_span),
                  options.max_take_spread_factor);
  } else {
    return;
  }
  t.failure = makeError(ErrorCode::NotAllowed, "schedule_slip",
                        "Take " + t.request.take_id + " lost its schedule: " + why +
                            "; the subject will have moved, capture the expression again.");
}

// Collects the oldest in-flight shot's frames and hands it on. Normal: until
// its deadline (read-out end + camera timeout), cut short by Abort/Interrupt.
// Brief (after a stop): only until its expected read-out end + tolerance.
void Sequencer::Impl::collectFront(Take& t, Collect mode) {
  InFlight& s = t.inflight.front();
  const TimeNs brief_deadline = s.readout_end_ns + options.timestamp_tolerance_ns;
  TimeNs deadline = mode == Collect::Brief ? brief_deadline : s.collect_deadline_ns;
  StopMask mask = mode == Collect::Brief ? StopMask::None : StopMask::Immediate;
  for (;;) {
    drain(t);
    if (s.error || s.complete()) break;
    const Wake wake = waitFor(deadline, [this] { return !inbox.empty(); }, "frames", mask);
    if (wake == Wake::Stop) {
      mode = Collect::Brief;
      deadline = std::min(deadline, brief_deadline);
      mask = StopMask::None;
      continue;
    }
    if (wake == Wake::Deadline) {
      drain(t);
      if (s.error || s.complete()) break;
      if (s.discard) break;  // superseded: nothing to report or count
      if (mode == Collect::Brief) {
        // Frames still to come will count as unexpected when they arrive.
        s.error = makeError(ErrorCode::NotAllowed, "cancelled",
                            shotName(s.work.shot.spec, s.work.shot.index) +
                                " was cancelled: the take stopped before its frames arrived.");
        s.retryable = false;
        break;
      }
      for (std::size_t c = 0; c < s.have.size(); ++c) {
        if (!s.have[c]) {
          s.have[c] = 1;
          failFrame(t, s, c, "frame_dropped", "delivered no frame in time");
        }
      }
      break;
    }
  }
  InFlight done = std::move(t.inflight.front());
  t.inflight.pop_front();
  finalize(t, std::move(done));
}

// Without waiting: hands on the oldest shots whose frames are all here, or
// that have failed, or whose collection deadline has passed, in shot order.
void Sequencer::Impl::collectArrived(Take& t) {
  drain(t);
  while (!t.inflight.empty() && !t.failure) {
    const InFlight& s = t.inflight.front();
    if (!s.error && !s.complete() && clock.now() < s.collect_deadline_ns) break;
    collectFront(t, Collect::Normal);
  }
}

void Sequencer::Impl::finalize(Take& t, InFlight&& s) {
  if (s.discard) return;
  if (s.error) {
    shotFailed(t, s.work, std::move(*s.error), s.retryable);
    return;
  }
  ShotCapture shot;
  shot.index = s.work.shot.index;
  shot.spec = s.work.shot.spec;
  shot.attempt = s.work.attempt;
  shot.planned_offset_ns = s.work.planned_offset_ns.value_or(s.deadline_ns - t.started_ns);
  shot.trigger_deadline_ns = s.deadline_ns;
  shot.planned_trigger_ns = t.started_ns + t.planned_offset_ns[static_cast<std::size_t>(shot.index)];
  shot.trigger_ns = s.trigger_ns;
  shot.take_start_ns = t.started_ns;
  if (!s.frames.empty()) {
    auto [lo, hi] = std::minmax_element(
        s.frames.begin(), s.frames.end(),
        [](const drivers::Frame& a, const drivers::Frame& b) { return a.timestamp_ns < b.timestamp_ns; });
    shot.skew_ns = hi->timestamp_ns - lo->timestamp_ns;
  }
  shot.readback = std::move(s.readback);
  shot.frames = std::move(s.frames);
  t.captured[static_cast<std::size_t>(shot.index)] = 1;
  spdlog::debug("sequencer: {} captured, trigger error {} us", shotName(shot.spec, shot.index),
                (shot.trigger_ns - shot.trigger_deadline_ns) / kMicrosecond);
  t.observer->onShotCaptured(std::move(shot));
}

void Sequencer::Impl::shotFailed(Take& t, const Work& w, Error e, bool retryable) {
  spdlog::warn("sequencer: take {}: {} attempt {} failed: {} ({})", t.request.take_id,
               shotName(w.shot.spec, w.shot.index), w.attempt, e.message, e.reason);
  t.observer->onShotFailed(w.shot.index, w.attempt, e);
  if (t.failure) return;
  if (!retryable) {
    if (e.reason != "cancelled") t.failure = std::move(e);
    return;
  }
  if (stopKind() != StopRequest::None) return;  // no re-shoots once stopping
  if (t.retries >= options.max_retries) {
    t.failure = std::move(e);
    return;
  }
  ++t.retries;
  shots_retaken.fetch_add(1);
  if (options.retry_scope == RetryScope::Shot) {
    Work again = w;
    again.attempt = w.attempt + 1;
    again.planned_offset_ns.reset();
    t.queue.push_front(again);
  } else {
    restartTake(t);
  }
}

// Whether a failure may be re-shot: not when the device it names has lost
// its link (asked now, so a camera named by a trigger's error is marked
// disconnected at once instead of at the next poll).
bool Sequencer::Impl::retryable(const Error& e) {
  if (e.reason == "disconnected") {
    if (drivers::Device* d = rig.find(e.device)) (void)d->linkUp();
    return false;
  }
  drivers::Device* d = rig.find(e.device);
  if (!d) return true;
  return d->linkUp() && d->state() != drivers::DeviceState::Disconnected;
}

// RetryScope::Take: every shot again, planned from where the polarizer is.
void Sequencer::Impl::restartTake(Take& t) {
  ++t.take_attempt;
  t.first_trigger_ns.reset();  // the spread counts from the new attempt's first trigger
  for (InFlight& s : t.inflight) s.discard = true;
  t.queue.clear();
  std::fill(t.captured.begin(), t.captured.end(), 0);
  const Plan again = makePlan(t.request.protocol, t.lat,
                              t.polarizer.value_or(rig.polarizer().commanded()),
                              t.request.keep_order);
  for (const PlannedShot& shot : again.shots) t.queue.push_back({shot, t.take_attempt, {}});
}

void Sequencer::Impl::raisePriority() {
  if (options.realtime_priority <= 0) return;
  sched_param param{};
  param.sched_priority = options.realtime_priority;
  const int rc = pthread_setschedparam(pthread_self(), SCHED_FIFO, &param);
  if (rc != 0 && !warned_priority) {
    warned_priority = true;
    spdlog::info("sequencer: running without real-time priority ({}); trigger timing may jitter",
                 std::strerror(rc));
  }
}

void Sequencer::Impl::runTake(Take& t) {
  raisePriority();
  spdlog::info("sequencer: take {} ({}, {} shots) starting", t.request.take_id,
               t.request.protocol.name, t.request.protocol.shots.size());
  const bool prepared = prepare(t);
  t.started_ns = clock.now();
  t.observer->onTakeStarted(t.plan, t.started_ns);
  if (prepared) {
    for (;;) {
      if (t.failure || stopKind() != StopRequest::None) break;
      if (!t.queue.empty()) {
        if (!checkDevices(t)) break;
        const Work w = t.queue.front();
        t.queue.pop_front();
        const Shoot r = shoot(t, w);
        if (r == Shoot::Stopped) break;
        // Earlier shots are collected while this one exposes and the next is
        // set up; the take waits for frames only beyond the in-flight bound.
        collectArrived(t);
        while (t.inflight.size() > options.shots_in_flight && !t.failure) collectFront(t, Collect::Normal);
      } else if (!t.inflight.empty()) {
        collectFront(t, Collect::Normal);
      } else {
        break;
      }
    }
  }
  endTake(t);
}

void Sequencer::Impl::endTake(Take& t) {
  const StopRequest stop_kind = stopKind();
  if (!t.inflight.empty()) {
    // AfterShot lets the shots in flight finish; anything else takes only
    // the frames already on their way.
    const bool finish = stop_kind == StopRequest::AfterShot && !t.failure;
    if (!finish) {
      // Never darken the light in the middle of an exposure.
      waitFor(t.inflight.back().exposure_end_ns, {}, "exposure end", StopMask::None);
      Status st = rig.light().safe();
      (void)st;  // retried below
    }
    while (!t.inflight.empty()) collectFront(t, finish ? Collect::Normal : Collect::Brief);
  }
  const TimeNs ended_ns = clock.now();

  drivers::Light& light = rig.light();
  Status dark = light.safe();
  if (!dark && light.state() == drivers::DeviceState::Fault && light.recover()) dark = light.safe();
  if (!dark) spdlog::error("sequencer: light {} did not go dark: {}", light.id(), dark.error().message);

  std::vector<drivers::Frame> leftover;
  {
    std::lock_guard lock(mutex);
    accepting = false;
    frames_unexpected.fetch_add(inbox.size());
    leftover.swap(inbox);
    inbox.reserve(options.frame_inbox);
  }
  leftover.clear();

  TakeOutcome outcome;
  outcome.plan = t.plan;
  outcome.started_ns = t.started_ns;
  outcome.ended_ns = ended_ns;
  outcome.shots_retaken = t.retries;
  const bool all = std::all_of(t.captured.begin(), t.captured.end(), [](char c) { return c != 0; });
  if (t.failure) {
    outcome.status = TakeStatus::Failed;
    outcome.error = t.failure;
  } else if (all && t.queue.empty()) {
    outcome.status = TakeStatus::Complete;
  } else {
    outcome.status = stop_kind == StopRequest::Abort ? TakeStatus::Aborted : TakeStatus::Interrupted;
  }
  {
    std::lock_guard lock(counters_mutex);
    last_trigger_error_us = t.trigger_error_us;
  }
  spdlog::info("sequencer: take {} {} after {:.1f} ms (planned {:.1f} ms), {} re-shoots{}{}",
               t.request.take_id, toString(outcome.status), nsToMs(ended_ns - t.started_ns),
               nsToMs(t.plan.duration_ns), t.retries, outcome.error ? ": " : "",
               outcome.error ? outcome.error->message : "");
  t.observer->onTakeEnded(outcome);
  {
    std::lock_guard lock(mutex);
    busy = false;
    stop = StopRequest::None;
  }
  cv.notify_all();
}

// ---------------------------------------------------------------------------
// Public interface

Sequencer::Sequencer(drivers::Rig& rig, Clock& clock, SequencerOptions options)
    : impl_(std::make_unique<Impl>(rig, clock, options)) {}

Sequencer::~Sequencer() { shutdown(); }

Status Sequencer::start() {
  std::lock_guard control(impl_->control_mutex);
  {
    std::lock_guard lock(impl_->mutex);
    if (impl_->started) return {};
  }
  Impl* impl = impl_.get();
  for (std::size_t i = 0; i < impl->cameras.size(); ++i) {
    Status st = impl->cameras[i]->start([impl](drivers::Frame&& f) { impl->onFrame(std::move(f)); });
    if (!st) {
      for (std::size_t j = 0; j < i; ++j) impl->cameras[j]->stop();
      return fromDevice(*impl->cameras[i], std::move(st).error());
    }
  }
  std::lock_guard lock(impl->mutex);
  impl->started = true;
  return {};
}

void Sequencer::shutdown() {
  bool was_started = false;
  {
    std::lock_guard lock(impl_->mutex);
    was_started = impl_->started;
    impl_->started = false;  // no new takes from here on
  }
  requestStop(StopRequest::Interrupt);
  std::lock_guard control(impl_->control_mutex);
  if (impl_->thread.joinable()) impl_->thread.join();
  if (!was_started) return;
  for (drivers::Camera* camera : impl_->cameras) camera->stop();
}

Status Sequencer::startTake(TakeRequest request, TakeObserver* observer) {
  if (request.protocol.shots.empty()) {
    return paramError("protocol", "empty_protocol",
                      "Protocol \"" + request.protocol.name + "\" has no shots.");
  }
  const auto refusal = [this]() -> std::optional<Error> {  // mutex held
    if (!impl_->started) {
      return makeError(ErrorCode::NotAllowed, "not_started", "The sequencer is not running.");
    }
    if (impl_->busy) {
      return makeError(ErrorCode::NotAllowed, "busy",
                       "A take is running; wait for it to end or queue the next one.");
    }
    return std::nullopt;
  };
  {
    // Refuse before taking control_mutex: an observer callback calling this
    // on the take thread must not wait for a shutdown that is joining it.
    std::lock_guard lock(impl_->mutex);
    if (auto e = refusal()) return std::move(*e);
  }
  std::lock_guard control(impl_->control_mutex);
  {
    std::lock_guard lock(impl_->mutex);
    if (auto e = refusal()) return std::move(*e);
    impl_->busy = true;
    impl_->stop = StopRequest::None;
    impl_->accepting = true;
    impl_->inbox.clear();
  }
  // The previous take's thread has finished its last callback (busy was
  // false), so this join does not wait for anything that matters.
  if (impl_->thread.joinable()) impl_->thread.join();
  Impl* impl = impl_.get();
  TakeObserver* obs = observer ? observer : &impl->null_observer;
  impl_->thread = std::thread([impl, obs, req = std::move(request)]() mutable {
    Impl::Take take;
    take.request = std::move(req);
    take.observer = obs;
    impl->runTake(take);
  });
  return {};
}

void Sequencer::requestStop(StopRequest kind) {
  if (kind == StopRequest::None) return;
  {
    std::lock_guard lock(impl_->mutex);
    if (!impl_->busy) return;
    // A stop-now request overrides "after the shot"; the first stop-now wins.
    if (impl_->stop == StopRequest::None ||
        (impl_->stop == StopRequest::AfterShot && kind != StopRequest::AfterShot)) {
      impl_->stop = kind;
    }
  }
  impl_->cv.notify_all();
}

bool Sequencer::busy() const { return impl_->busy.load(); }

bool Sequencer::waitIdle(TimeNs deadline) {
  std::unique_lock lock(impl_->mutex);
  return impl_->clock.waitUntil(lock, impl_->cv, deadline, [this] { return !impl_->busy.load(); });
}

bool TriggerCheck::allExposed() const {
  if (error) return false;
  return std::all_of(cameras.begin(), cameras.end(), [](const CameraResult& c) { return c.exposed; });
}

nlohmann::json TriggerCheck::toJson() const {
  nlohmann::json list = nlohmann::json::array();
  for (const CameraResult& c : cameras) {
    nlohmann::json j = {{"id", c.id}, {"exposed", c.exposed}};
    if (c.exposed) j["latency_ms"] = c.latency_ms;
    list.push_back(j);
  }
  nlohmann::json j = {{"ok", allExposed()}, {"cameras", list}};
  if (error) j["error"] = {{"reason", error->reason}, {"message", error->message}, {"device", error->device}};
  return j;
}

TriggerCheck Sequencer::checkTrigger() {
  Impl& m = *impl_;
  TriggerCheck out;
  {
    std::lock_guard lock(m.mutex);
    if (!m.started || m.busy) {
      out.error = makeError(ErrorCode::NotAllowed, "busy",
                            m.started ? "A take is running; the trigger check needs an idle rig."
                                      : "The sequencer is not running.");
      return out;
    }
    m.busy = true;  // no take starts meanwhile
    m.probing = true;
    m.probe_seen.assign(m.cameras.size(), std::nullopt);
  }
  // As long as a take would wait for these frames (the pulse's jitter too).
  const Latencies lat = latenciesOf(m.rig);
  TimeNs wait_ns = 0;
  for (drivers::Camera* camera : m.cameras) {
    const drivers::CameraModel model = camera->model();
    const TimeNs timeout = camera->timing().timeout_ns > 0 ? camera->timing().timeout_ns : m.options.frame_timeout_ns;
    wait_ns = std::max(wait_ns, lat.trigger_jitter_ns + model.trigger_to_exposure_ns + model.exposure_ns +
                                    model.readout_ns + timeout);
  }
  Result<TimeNs> fired = m.rig.trigger().fire();
  {
    std::unique_lock lock(m.mutex);
    if (fired) {
      m.clock.waitUntil(lock, m.cv, *fired + wait_ns, [&] {
        return std::all_of(m.probe_seen.begin(), m.probe_seen.end(), [](const auto& s) { return s.has_value(); });
      });
    } else {
      out.error = fromDevice(m.rig.trigger(), std::move(fired).error());
    }
    for (std::size_t c = 0; c < m.cameras.size(); ++c) {
      TriggerCheck::CameraResult r;
      r.id = m.cameras[c]->id();
      r.exposed = fired && m.probe_seen[c].has_value();
      if (r.exposed) r.latency_ms = nsToMs(*m.probe_seen[c] - *fired);
      out.cameras.push_back(r);
    }
    m.probing = false;
    m.busy = false;
  }
  m.cv.notify_all();
  for (const TriggerCheck::CameraResult& r : out.cameras)
    if (!r.exposed && !out.error)
      spdlog::warn("trigger check: camera {} gave no frame for a pulse of trigger {}: check its trigger wiring "
                   "and trigger settings",
                   r.id, m.rig.trigger().id());
  return out;
}

Plan Sequencer::preview(const CaptureProtocol& protocol, bool keep_order) const {
  return makePlan(protocol, latenciesOf(impl_->rig), impl_->rig.polarizer().commanded(),
                  keep_order);
}

SequencerCounters Sequencer::counters() const {
  SequencerCounters c;
  c.frames_dropped = impl_->frames_dropped.load();
  c.frames_unexpected = impl_->frames_unexpected.load();
  c.inbox_overflow = impl_->inbox_overflow.load();
  c.shots_retaken = impl_->shots_retaken.load();
  c.probe_frames = impl_->probe_frames.load();
  std::lock_guard lock(impl_->counters_mutex);
  c.trigger_error_us = impl_->last_trigger_error_us;
  return c;
}

}  // namespace polarig::sequencer
