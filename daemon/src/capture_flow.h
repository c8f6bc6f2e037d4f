// What runs when: the server-side queue with its hold items, pause (deferred
// or immediate, with the retake it implies), resume and abort, as one state
// machine with no device, disk or thread of its own. Starting and stopping
// takes, darkening the light and telling clients go through a FlowHost, so
// the logic is tested on a stub (tests/unit/daemon/capture_flow_test.cpp).
//
// Calls that may start a take (queueAdd, queueStart, queueContinue, resume,
// advance) run on the capture service's command thread, one at a time, and
// call FlowHost::startTake without the flow's lock held. takeEnded may come
// from another thread.
// Thread-safety: thread-safe.
#pragma once

#include <deque>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"
#include "polarig/sequencer/sequencer.h"

namespace polarig::daemon {

using nlohmann::json;

struct QueueItem {
  std::string item_id;  // empty: a capture.start take, not from the queue
  std::string expression;
  std::string protocol;
  bool hold = false;
  std::string prompt;
  json toJson() const;
};

// rig.status.state: what the flow is doing (fault: idle with a device not ok).
enum class RigState { Idle, Capturing, Paused, Holding, Fault };
std::string toString(RigState s);

class FlowHost {
 public:
  virtual ~FlowHost() = default;
  // Starts a take of `item` now and reports it to takeStarting() before the
  // sequencer runs it. Its answer is capture.start's. No flow lock held.
  virtual Result<json> startTake(const QueueItem& item) = 0;
  virtual void stopTake(sequencer::StopRequest kind) = 0;
  virtual void darken() = 0;  // abort with nothing running: the light goes dark
  virtual bool sessionOpen() const = 0;
  virtual bool devicesOk() const = 0;  // idle rather than fault
  // Events (state.changed, queue.changed, queue.holding). Called with the
  // flow's lock held: publish and return, never call back into the flow.
  virtual void publish(const std::string& type, json fields) = 0;
};

class CaptureFlow {
 public:
  explicit CaptureFlow(FlowHost& host);

  // The take started by FlowHost::startTake is about to run (before the
  // sequencer starts it, so that an immediate end finds it).
  void takeStarting(const std::string& take_id, const QueueItem& item);
  // startTake failed after takeStarting.
  void takeNotStarted(const std::string& take_id);
  // The take ended with `status` (after its manifest is final): the queue
  // item goes back on failure, a pending pause or queue stop takes effect.
  void takeEnded(const std::string& take_id, sequencer::TakeStatus status);
  // On the command thread after takeEnded: a resume asked for while the take
  // was ending, or the queue's next item.
  void afterTake();

  // Busy checks of capture.start and session.close (nullopt: allowed).
  std::optional<Error> refuseStart(bool sequencer_busy) const;
  std::optional<Error> refuseSessionClose() const;

  Result<json> pause(const std::string& mode);
  Result<json> resume();  // capture.resume
  Result<json> abort();
  Result<json> queueAdd(std::vector<QueueItem> items, std::optional<std::size_t> position);
  Result<json> queueList() const;
  Result<json> queueRemove(const std::string& item_id);
  Result<json> queueClear();
  Result<json> queueStart();
  Result<json> queueContinue();
  Result<json> queueStop();
  // Re-derives idle/fault (after a device state change) when nothing runs.
  void devicesChanged();
  // SIGTERM: the queue stops and nothing resumes.
  void shutdown();

  RigState state() const;
  // rig.status's part: {state, queue: {items, running, holding?}}. A copy
  // under a lock of its own, rebuilt before each event the flow publishes,
  // so a FlowHost::publish may read it.
  json snapshot() const;
  void refreshSnapshot();

 private:
  // What the end of the take in progress leads to.
  enum class AfterTake {
    Continue,       // the queue (if running) goes on
    PauseDeferred,  // capture.pause deferred: paused once the take ends
    PausedNow,      // capture.pause immediate: the take stops after its shot; paused
    ResumeAfter,    // paused now, resumed meanwhile: resume once the take has ended
  };
  enum class QueueMode { Stopped, Running, StopAfterTake };

  struct Current {
    std::string take_id;
    QueueItem item;
  };

  bool pausedLocked() const;
  void snapshotLocked();
  bool queueRunningLocked() const { return queue_ != QueueMode::Stopped; }
  RigState idleStateLocked() const;
  void setStateLocked(RigState s);
  void publishQueueChangedLocked(const std::string& why);
  Result<json> resumeFromPaused();  // command thread; paused with nothing running
  void advance();                   // command thread
  Result<json> start(const QueueItem& item);  // host startTake, no lock held

  FlowHost& host_;
  mutable std::mutex mutex_;
  RigState state_ = RigState::Idle;
  std::optional<Current> current_;
  AfterTake after_ = AfterTake::Continue;
  bool resume_pending_ = false;  // takeEnded from ResumeAfter, for afterTake()
  QueueMode queue_ = QueueMode::Stopped;
  std::deque<QueueItem> items_;
  std::optional<QueueItem> holding_;
  std::optional<QueueItem> retake_;  // to capture again on resume (immediate pause)
  std::string retake_for_;           // the take whose interruption retake_ redoes
  bool stopping_ = false;
  std::uint64_t next_item_ = 1;

  mutable std::mutex snapshot_mutex_;  // taken under mutex_, never the other way
  json snapshot_;
};

}  // namespace polarig::daemon
