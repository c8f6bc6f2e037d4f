// The daemon's state machine: sessions, takes, the server-side queue with hold
// items, pause/resume/abort, the lock and the counters. It joins the sequencer
// (which captures), storage (which writes) and the event bus (which tells).
// Every public method is quick and never blocks on devices or disk, so the
// socket handlers may call it from the I/O thread.
// Thread-safety: thread-safe.
#pragma once

#include <deque>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "polarig/config/rig_config.h"
#include "polarig/drivers/registry.h"
#include "polarig/sequencer/sequencer.h"
#include "polarig/storage/session_store.h"
#include "reconstruction_runner.h"
#include "worker.h"

namespace polarig::daemon {

using nlohmann::json;

// Publishes one event: (type, fields). Provided by the server.
using Publish = std::function<void(const std::string&, json)>;
// Answers a deferred call (capture.wait) exactly once.
using Answer = std::function<void(Result<json>)>;

enum class RigState { Idle, Capturing, Paused, Holding, Fault };
std::string toString(RigState s);

class CaptureService {
 public:
  CaptureService(const config::RigConfig& config, drivers::Rig& rig, sequencer::Sequencer& sequencer,
                 storage::SessionStore& store, storage::FrameWriter& writer, Publish publish);
  ~CaptureService();

  Result<json> rigInfo() const;
  Result<json> rigStatus() const;
  Result<json> devicesList() const;
  Result<json> devicesSet(const json& params);
  // devices.probe (Ext): what hardware answers, against what the rig config
  // expects. Runs the prober on its own thread (discovery takes seconds);
  // calls arriving meanwhile share the probe in progress.
  void devicesProbe(const json& params, Answer answer);
  using Prober = std::function<json()>;
  // Files stored with every take beyond the cameras' own (the truth of
  // simulated peers the daemon hosts).
  using AttachmentSource = std::function<std::vector<drivers::Attachment>()>;
  void setAttachmentSource(AttachmentSource source) { attachment_source_ = std::move(source); }
  void setProber(Prober prober) { prober_ = std::move(prober); }

  Result<json> sessionOpen(const json& params);
  Result<json> sessionClose(const json& params);
  Result<json> sessionGet(const json& params) const;
  Result<json> sessionList(const json& params) const;

  Result<json> captureStart(const json& params);
  void captureWait(const json& params, Answer answer);
  Result<json> capturePause(const json& params);
  Result<json> captureResume(const json& params);
  Result<json> captureAbort(const json& params);

  Result<json> queueAdd(const json& params);
  Result<json> queueList(const json& params) const;
  Result<json> queueRemove(const json& params);
  Result<json> queueClear(const json& params);
  Result<json> queueStart(const json& params);
  Result<json> queueContinue(const json& params);
  Result<json> queueStop(const json& params);

  Result<json> lockAcquire(const json& params);
  Result<json> lockRelease(const json& params);
  // For the server's lock hook: an error if a mutating call may not run.
  std::optional<Error> checkLock(const json& params) const;

  Result<json> simFault(const json& params);

  // Where complete takes go to be reconstructed (none: not reconstructed).
  void setReconstruction(ReconstructionRunner* runner) { recon_ = runner; }
  // A take's reconstruction verdict: into its take.json and into the answer
  // capture.wait gives for it. Any thread.
  void recordQc(const std::string& take_id, const std::filesystem::path& take_dir, const json& qc);
  // Called from the server when events are dropped, for the counters.
  void setEventsDroppedSource(std::function<std::uint64_t()> f);
  // Device state changes (from the device kit's listeners).
  void onDeviceState(const std::string& id, drivers::DeviceState state, const std::string& reason);

  // SIGTERM/SIGINT: the take in progress ends "interrupted", everything
  // written stays; waits (bounded) for storage to finish.
  void shutdown(TimeNs deadline);

 private:
  struct QueueItem {
    std::string item_id;
    std::string expression;
    std::string protocol;
    bool hold = false;
    std::string prompt;
    json toJson() const;
  };
  struct TakeRun;  // one take in flight: its recorder and progress
  class Observer;
  enum class PauseRequest { None, Deferred };

  Result<CaptureProtocol> protocolFor(const json& params, const std::string& field) const;
  Result<QueueItem> parseItem(const json& item, const std::string& field) const;
  // Starts a take now; the caller holds mutex_ and has checked the state.
  Result<json> beginTakeLocked(const QueueItem& item);
  // Leaves the paused state: retakes an interrupted expression, or lets the
  // queue go on.
  Result<json> resumeLocked();
  Status recoverDevices();
  void takeEnded(std::shared_ptr<TakeRun> run, const sequencer::TakeOutcome& outcome);
  // Decides what runs next once a take has ended (queue, pause, hold).
  void advanceLocked();
  void setStateLocked(RigState s);
  RigState derivedIdleStateLocked() const;
  json statusLocked() const;
  json takeResultLocked(const std::string& take_id) const;
  void publishQueueChangedLocked(const std::string& why);

  const config::RigConfig& config_;
  drivers::Rig& rig_;
  sequencer::Sequencer& sequencer_;
  storage::SessionStore& store_;
  storage::FrameWriter& writer_;
  Publish publish_;
  Worker worker_;

  mutable std::mutex mutex_;
  RigState state_ = RigState::Idle;
  std::shared_ptr<TakeRun> current_;
  std::deque<QueueItem> queue_;
  bool queue_running_ = false;
  std::optional<QueueItem> holding_;      // the hold item waiting for queue.continue
  std::optional<QueueItem> retake_;       // interrupted by an immediate pause
  std::string retake_for_;                // the take whose interruption retake_ redoes
  bool resume_when_ended_ = false;        // resume asked while the take was still ending
  bool pause_after_take_ = false;
  bool paused_ = false;
  bool stop_queue_after_take_ = false;
  bool shutting_down_ = false;
  std::uint64_t next_item_ = 1;
  std::uint64_t next_waiter_ = 1;
  static constexpr std::size_t kEndedKept = 1024;  // capture.wait answers kept in memory
  std::map<std::string, json> ended_;     // take_id -> capture.wait result
  std::deque<std::string> ended_order_;
  std::multimap<std::string, std::pair<std::uint64_t, Answer>> waiters_;
  std::optional<std::string> lock_key_;
  std::string lock_owner_;
  std::map<std::string, std::uint64_t> counters_;
  std::function<std::uint64_t()> events_dropped_;
  ReconstructionRunner* recon_ = nullptr;
  Prober prober_;
  AttachmentSource attachment_source_;
  std::vector<Answer> probe_waiters_;  // under mutex_; non-empty while a probe runs
  Worker probe_worker_;                // last member: stopped (joined) first
};

}  // namespace polarig::daemon
