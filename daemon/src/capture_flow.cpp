#include "capture_flow.h"

#include <spdlog/spdlog.h>

namespace polarig::daemon {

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

json QueueItem::toJson() const {
  json j = {{"item_id", item_id}, {"expression", expression}, {"protocol", protocol}, {"hold", hold}};
  if (!prompt.empty()) j["prompt"] = prompt;
  return j;
}

namespace {

Error notAllowed(const std::string& reason, const std::string& message) {
  return makeError(ErrorCode::NotAllowed, reason, message);
}

}  // namespace

CaptureFlow::CaptureFlow(FlowHost& host) : host_(host) {
  std::lock_guard<std::mutex> g(mutex_);
  state_ = idleStateLocked();
  snapshotLocked();
}

bool CaptureFlow::pausedLocked() const {
  return state_ == RigState::Paused || after_ == AfterTake::PausedNow || after_ == AfterTake::ResumeAfter;
}

RigState CaptureFlow::idleStateLocked() const { return host_.devicesOk() ? RigState::Idle : RigState::Fault; }

void CaptureFlow::setStateLocked(RigState s) {
  snapshotLocked();
  if (s == state_) return;
  const RigState old = state_;
  state_ = s;
  snapshotLocked();
  host_.publish("state.changed", {{"state", toString(s)}, {"previous", toString(old)}});
}

void CaptureFlow::publishQueueChangedLocked(const std::string& why) {
  json items = json::array();
  for (const auto& q : items_) items.push_back(q.item_id);
  snapshotLocked();
  host_.publish("queue.changed", {{"reason", why}, {"items", items}, {"running", queueRunningLocked()}});
}

RigState CaptureFlow::state() const {
  std::lock_guard<std::mutex> g(mutex_);
  return state_;
}

void CaptureFlow::snapshotLocked() {
  json queue = {{"items", items_.size()}, {"running", queueRunningLocked()}};
  if (holding_) queue["holding"] = holding_->toJson();
  json s = {{"state", toString(state_)}, {"queue", queue}};
  std::lock_guard<std::mutex> g(snapshot_mutex_);
  snapshot_ = std::move(s);
}

void CaptureFlow::refreshSnapshot() {
  std::lock_guard<std::mutex> g(mutex_);
  snapshotLocked();
}

json CaptureFlow::snapshot() const {
  std::lock_guard<std::mutex> g(snapshot_mutex_);
  return snapshot_;
}

// ----------------------------------------------------------------- takes

Result<json> CaptureFlow::start(const QueueItem& item) { return host_.startTake(item); }

void CaptureFlow::takeStarting(const std::string& take_id, const QueueItem& item) {
  std::lock_guard<std::mutex> g(mutex_);
  current_ = Current{take_id, item};
  setStateLocked(RigState::Capturing);
}

void CaptureFlow::takeNotStarted(const std::string& take_id) {
  std::lock_guard<std::mutex> g(mutex_);
  if (current_ && current_->take_id == take_id) current_.reset();
  setStateLocked(idleStateLocked());
}

void CaptureFlow::takeEnded(const std::string& take_id, sequencer::TakeStatus st) {
  std::lock_guard<std::mutex> g(mutex_);
  if (!current_ || current_->take_id != take_id) return;
  const QueueItem item = current_->item;
  current_.reset();
  // An immediate pause retakes the expression only if the take really was
  // interrupted; one that completed (or failed) anyway needs no retake.
  if (retake_ && retake_for_ == take_id && st != sequencer::TakeStatus::Interrupted) {
    retake_.reset();
    retake_for_.clear();
  }
  // A completed item was consumed when its take started; a failed one goes
  // back to the front, whole, so queue.start retries it.
  if (!item.item_id.empty() && st == sequencer::TakeStatus::Failed) {
    items_.push_front(item);
    queue_ = QueueMode::Stopped;
    publishQueueChangedLocked("take_failed");
  }
  if (st == sequencer::TakeStatus::Aborted) queue_ = QueueMode::Stopped;
  if (queue_ == QueueMode::StopAfterTake) {
    queue_ = QueueMode::Stopped;
    publishQueueChangedLocked("stopped");
  }
  const bool pause = after_ != AfterTake::Continue && !stopping_;
  resume_pending_ = after_ == AfterTake::ResumeAfter && !stopping_;
  after_ = AfterTake::Continue;
  setStateLocked(pause ? RigState::Paused : idleStateLocked());
}

void CaptureFlow::afterTake() {
  bool resume_now = false;
  {
    std::lock_guard<std::mutex> g(mutex_);
    resume_now = resume_pending_ && state_ == RigState::Paused && !stopping_;
    resume_pending_ = false;
  }
  if (!resume_now) return advance();
  if (auto r = resumeFromPaused(); !r)
    spdlog::error("resume after the interrupted take failed: {}", r.error().message);
}

void CaptureFlow::advance() {
  QueueItem item;
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (stopping_ || !queueRunningLocked() || current_ || pausedLocked() || holding_) return;
    if (items_.empty()) {
      queue_ = QueueMode::Stopped;
      publishQueueChangedLocked("finished");
      setStateLocked(idleStateLocked());
      return;
    }
    if (!host_.sessionOpen()) {
      queue_ = QueueMode::Stopped;
      publishQueueChangedLocked("no_session");
      return;
    }
    item = items_.front();
    items_.pop_front();
    if (item.hold) {
      holding_ = item;
      setStateLocked(RigState::Holding);
      host_.publish("queue.holding", {{"item_id", item.item_id}, {"expression", item.expression},
                                      {"prompt", item.prompt}, {"protocol", item.protocol}});
      publishQueueChangedLocked("holding");
      return;
    }
  }
  auto r = start(item);
  std::lock_guard<std::mutex> g(mutex_);
  if (!r) {
    items_.push_front(item);
    queue_ = QueueMode::Stopped;
    spdlog::error("queue stopped: item {} ({}) could not start: {}", item.item_id, item.expression, r.error().message);
    host_.publish("queue.changed", {{"reason", "start_failed"}, {"item_id", item.item_id},
                                    {"error", {{"reason", r.error().reason}, {"message", r.error().message},
                                               {"device", r.error().device}}}});
    setStateLocked(idleStateLocked());
    return;
  }
  publishQueueChangedLocked("started_item");
}

std::optional<Error> CaptureFlow::refuseStart(bool sequencer_busy) const {
  std::lock_guard<std::mutex> g(mutex_);
  if (stopping_) return notAllowed("busy", "the daemon is stopping");
  if (!host_.sessionOpen()) return notAllowed("no_session", "open a session first (session.open)");
  if (current_ || sequencer_busy || queueRunningLocked() || holding_)
    return notAllowed("busy", "a take or the queue is running: add takes to the queue instead");
  if (pausedLocked()) return notAllowed("busy", "capture is paused: resume or abort first");
  return std::nullopt;
}

std::optional<Error> CaptureFlow::refuseSessionClose() const {
  std::lock_guard<std::mutex> g(mutex_);
  if (current_ || queueRunningLocked() || holding_ || pausedLocked())
    return notAllowed("busy", "a take or the queue is still running: stop or abort it first");
  return std::nullopt;
}

// ------------------------------------------------------- pause, resume, abort

Result<json> CaptureFlow::pause(const std::string& m) {
  std::lock_guard<std::mutex> g(mutex_);
  if (pausedLocked()) return json{{"state", "paused"}, {"mode", m}};
  if (!current_ && !queueRunningLocked() && !holding_)
    return notAllowed("not_running", "nothing is capturing: there is nothing to pause");
  if (m == "immediate" && current_) {
    // Stop after the current shot; the expression is captured again from its
    // first shot on resume (a face does not hold still across a pause).
    retake_ = current_->item;
    retake_->hold = false;  // the operator resumes explicitly: no second prompt
    retake_for_ = current_->take_id;
    after_ = AfterTake::PausedNow;
    host_.stopTake(sequencer::StopRequest::AfterShot);
  } else if (current_) {
    after_ = AfterTake::PauseDeferred;
  } else {
    if (holding_) items_.push_front(*holding_);  // held again after resume
    holding_.reset();
    setStateLocked(RigState::Paused);
  }
  spdlog::info("capture pause requested ({})", m);
  return json{{"mode", m}, {"state", toString(state_)}};
}

Result<json> CaptureFlow::resume() {
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (after_ == AfterTake::PauseDeferred && current_) {
      after_ = AfterTake::Continue;  // the pause had not taken effect yet
      return json{{"state", toString(state_)}};
    }
    if (!pausedLocked()) return notAllowed("not_paused", "capture is not paused");
    if (current_) {
      // The interrupted take is still being saved; resume as soon as it is.
      after_ = AfterTake::ResumeAfter;
      return json{{"state", toString(state_)}, {"resuming", true}};
    }
  }
  return resumeFromPaused();
}

Result<json> CaptureFlow::resumeFromPaused() {
  std::optional<QueueItem> retake;
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (retake_) {
      retake = *retake_;
      retake_.reset();
      if (!host_.sessionOpen()) {
        setStateLocked(idleStateLocked());
        return notAllowed("no_session", "the session was closed while paused");
      }
    } else {
      setStateLocked(idleStateLocked());
    }
  }
  if (!retake) {
    advance();
    std::lock_guard<std::mutex> g(mutex_);
    return json{{"state", toString(state_)}};
  }
  auto r = start(*retake);
  std::lock_guard<std::mutex> g(mutex_);
  if (!r) {
    retake_ = retake;
    setStateLocked(RigState::Paused);
    return r;
  }
  return json{{"state", toString(state_)}, {"retake", r.value()}};
}

Result<json> CaptureFlow::abort() {
  json aborted = nullptr;
  {
    std::lock_guard<std::mutex> g(mutex_);
    const bool anything = current_ || queueRunningLocked() || holding_ || pausedLocked();
    if (!anything) return notAllowed("not_running", "nothing is capturing: there is nothing to abort");
    queue_ = QueueMode::Stopped;
    holding_.reset();
    retake_.reset();
    after_ = AfterTake::Continue;
    if (current_) {
      aborted = current_->take_id;
      host_.stopTake(sequencer::StopRequest::Abort);  // it darkens once the exposure is over
    } else {
      setStateLocked(idleStateLocked());
    }
    publishQueueChangedLocked("aborted");
  }
  if (aborted.is_null()) host_.darken();
  spdlog::warn("capture aborted by request");
  return json{{"aborted", aborted}};
}

// ---------------------------------------------------------------------- queue

Result<json> CaptureFlow::queueAdd(std::vector<QueueItem> items, std::optional<std::size_t> position) {
  json out = json::array();
  {
    std::lock_guard<std::mutex> g(mutex_);
    const std::size_t pos = std::min(position.value_or(items_.size()), items_.size());
    for (auto& q : items) {
      q.item_id = "q" + std::to_string(next_item_++);
      out.push_back(q.toJson());
    }
    items_.insert(items_.begin() + static_cast<std::ptrdiff_t>(pos), items.begin(), items.end());
    publishQueueChangedLocked("added");
  }
  advance();
  return json{{"items", out}};
}

Result<json> CaptureFlow::queueList() const {
  std::lock_guard<std::mutex> g(mutex_);
  json items = json::array();
  for (const auto& q : items_) items.push_back(q.toJson());
  json current = nullptr;
  if (holding_) current = holding_->toJson(), current["state"] = "holding";
  else if (current_ && !current_->item.item_id.empty())
    current = {{"item_id", current_->item.item_id}, {"expression", current_->item.expression},
               {"take_id", current_->take_id}, {"state", "capturing"}};
  return json{{"items", items}, {"running", queueRunningLocked()}, {"current", current}};
}

Result<json> CaptureFlow::queueRemove(const std::string& id) {
  std::lock_guard<std::mutex> g(mutex_);
  for (auto it = items_.begin(); it != items_.end(); ++it)
    if (it->item_id == id) {
      items_.erase(it);
      publishQueueChangedLocked("removed");
      return json{{"removed", id}};
    }
  return makeError(ErrorCode::NotFound, "no_such_item", "no queued item \"" + id + "\"");
}

Result<json> CaptureFlow::queueClear() {
  std::lock_guard<std::mutex> g(mutex_);
  const std::size_t n = items_.size();
  items_.clear();
  publishQueueChangedLocked("cleared");
  return json{{"removed", n}};
}

Result<json> CaptureFlow::queueStart() {
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (!host_.sessionOpen()) return notAllowed("no_session", "open a session first (session.open)");
    if (queueRunningLocked()) return notAllowed("busy", "the queue is already running");
    if (current_) return notAllowed("busy", "a take is running; start the queue when it ends");
    if (pausedLocked()) return notAllowed("busy", "capture is paused: resume first");
    if (items_.empty()) return notAllowed("queue_empty", "the queue is empty: add items first (queue.add)");
    queue_ = QueueMode::Running;
    publishQueueChangedLocked("started");
  }
  advance();
  std::lock_guard<std::mutex> g(mutex_);
  return json{{"running", queueRunningLocked()}, {"state", toString(state_)}};
}

Result<json> CaptureFlow::queueContinue() {
  QueueItem item;
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (!holding_) return notAllowed("not_holding", "the queue is not holding for a prompt");
    item = *holding_;
    holding_.reset();
  }
  auto r = start(item);
  std::lock_guard<std::mutex> g(mutex_);
  if (!r) {
    holding_ = item;
    setStateLocked(RigState::Holding);
    return r;
  }
  publishQueueChangedLocked("continued");
  return json{{"take_id", r.value()["take_id"]}, {"item_id", item.item_id}};
}

Result<json> CaptureFlow::queueStop() {
  std::lock_guard<std::mutex> g(mutex_);
  if (!queueRunningLocked()) return notAllowed("not_running", "the queue is not running");
  if (holding_) {
    items_.push_front(*holding_);
    holding_.reset();
    queue_ = QueueMode::Stopped;
    setStateLocked(idleStateLocked());
    publishQueueChangedLocked("stopped");
  } else if (current_) {
    queue_ = QueueMode::StopAfterTake;
  } else {
    queue_ = QueueMode::Stopped;
    publishQueueChangedLocked("stopped");
  }
  return json{{"running", queueRunningLocked()}, {"stopping", queue_ == QueueMode::StopAfterTake}};
}

void CaptureFlow::devicesChanged() {
  std::lock_guard<std::mutex> g(mutex_);
  if (state_ == RigState::Idle || state_ == RigState::Fault) setStateLocked(idleStateLocked());
}

void CaptureFlow::shutdown() {
  std::lock_guard<std::mutex> g(mutex_);
  stopping_ = true;
  queue_ = QueueMode::Stopped;
}

}  // namespace polarig::daemon
