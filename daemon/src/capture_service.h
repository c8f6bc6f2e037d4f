// The capture daemon's service: sessions, takes, the queue, the lock and the
// counters, joining the sequencer (which captures), storage (which writes)
// and the event bus (which tells). It is made of parts with one job each:
// the command thread (CommandQueue), the rig lock (RigLock), what runs when
// (CaptureFlow: queue, hold, pause, resume, abort; this class is its
// FlowHost), the take runner (startTake, Observer, takeEnded) and the
// capture.wait answers (TakeResults).
//
// Threads: requests arrive on the server's I/O thread. A method that touches
// a device or the disk only checks its parameters there (a -32602 is answered
// at once) and returns a Command; run() queues it for the command thread
// (one, bounded, in arrival order), which answers when it has run. rig.info,
// rig.status (a snapshot), the lock methods and checkLock never wait for
// devices or the disk and answer on the I/O thread. No lock is held across
// disk or device I/O, so neither the take's own callbacks (writer threads)
// nor the I/O thread wait behind one.
// Thread-safety: thread-safe.
#pragma once

#include <atomic>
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
#include "capture_flow.h"
#include "command_queue.h"
#include "reconstruction_worker.h"
#include "rig_lock.h"
#include "take_results.h"
#include "reconstruction_runner.h"
#include "worker.h"

namespace polarig::daemon {

using nlohmann::json;

// Publishes one event: (type, fields). Provided by the server.
using Publish = std::function<void(const std::string&, json)>;

class CaptureService final : private FlowHost {
 public:
  CaptureService(const config::RigConfig& config, drivers::Rig& rig, sequencer::Sequencer& sequencer,
                 storage::SessionStore& store, storage::FrameWriter& writer, Publish publish);
  ~CaptureService() override;

  // Answers `command` now if it is an error (bad parameters), else queues it
  // for the command thread, which answers once it has run. Refused with
  // -32001 busy (counted: requests_refused) while kMaxCommandsWaiting wait.
  void run(Result<Command> command, Answer answer);
  static constexpr std::size_t kMaxCommandsWaiting = 256;

  // On the I/O thread: never block.
  Result<json> rigInfo() const;
  Result<json> rigStatus() const;

  Result<Command> devicesList(const json& params);
  Result<Command> devicesSet(const json& params);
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

  Result<Command> sessionOpen(const json& params);
  Result<Command> sessionClose(const json& params);
  Result<Command> sessionGet(const json& params);
  Result<Command> sessionList(const json& params);

  Result<Command> captureStart(const json& params);
  // Checks its parameters at once; looks the take up on the command thread
  // and answers when the take ends (or its timeout_s passes).
  void captureWait(const json& params, Answer answer);
  static constexpr double kMaxWaitSeconds = 1e9;
  Result<Command> capturePause(const json& params);
  Result<Command> captureResume(const json& params);
  Result<Command> captureAbort(const json& params);

  Result<Command> queueAdd(const json& params);
  Result<Command> queueList(const json& params);
  Result<Command> queueRemove(const json& params);
  Result<Command> queueClear(const json& params);
  Result<Command> queueStart(const json& params);
  Result<Command> queueContinue(const json& params);
  Result<Command> queueStop(const json& params);

  // On the I/O thread (in memory only).
  Result<json> lockAcquire(const json& params);
  Result<json> lockRelease(const json& params);
  // For the server's lock hook: an error if a mutating call may not run.
  std::optional<Error> checkLock(const json& params) const;

  Result<Command> simFault(const json& params);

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
  struct TakeRun;  // one take in flight: its recorder and progress
  class Observer;

  Result<CaptureProtocol> protocolFor(const json& params, const std::string& field) const;
  Result<QueueItem> parseItem(const json& item, const std::string& field) const;
  // FlowHost. startTake runs on the command thread with no lock held (the
  // flow has checked that nothing runs): device recovery, the take's
  // directory and manifest, the sequencer.
  Result<json> startTake(const QueueItem& item) override;
  void stopTake(sequencer::StopRequest kind) override { sequencer_.requestStop(kind); }
  void darken() override;
  bool sessionOpen() const override;
  bool devicesOk() const override;
  void publish(const std::string& type, json fields) override;

  void waitForTake(const std::string& take_id, double timeout_s, Answer answer);
  Status recoverDevices();
  void takeEnded(std::shared_ptr<TakeRun> run, const sequencer::TakeOutcome& outcome);
  // Rebuilds the rig.status snapshot (mutex_ held; never calls the flow's
  // locked methods, only its snapshot).
  void refreshStatusLocked();
  void refreshStatus();
  // The open session as the store has it now (reads it: not under mutex_).
  void refreshSession();

  const config::RigConfig& config_;
  drivers::Rig& rig_;
  sequencer::Sequencer& sequencer_;
  storage::SessionStore& store_;
  storage::FrameWriter& writer_;
  Publish publish_;
  Worker worker_;           // take ends, capture.wait time-outs, state re-derivation
  CommandQueue commands_;   // the command thread: requests that touch devices or the disk

  // The take in progress and the open session; never held across I/O, and
  // never while calling into flow_ (which calls back into sessionOpen()).
  mutable std::mutex mutex_;
  std::shared_ptr<TakeRun> current_;
  std::optional<storage::SessionInfo> session_;  // the open session, as last read from the store
  TakeResults results_{1024};  // capture.wait: ended takes in memory, waiters

  RigLock lock_;  // checked on the I/O thread; its own lock

  // rig.status: the state part, rebuilt on every change; counters and the
  // take's progress are read live (atomics) when it is asked for.
  mutable std::mutex status_mutex_;
  json status_;
  std::size_t status_hash_ = 0;  // of status_.dump(), for status_uid
  std::shared_ptr<TakeRun> status_run_;

  // Fixed keys, made in the constructor: updated without mutex_.
  std::map<std::string, std::atomic<std::uint64_t>> counters_;
  std::function<std::uint64_t()> events_dropped_;
  ReconstructionRunner* recon_ = nullptr;
  Prober prober_;
  AttachmentSource attachment_source_;
  std::vector<Answer> probe_waiters_;  // under mutex_; non-empty while a probe runs
  CaptureFlow flow_{*this};           // after what its host calls use
  Worker probe_worker_;                // last member: stopped (joined) first
};

}  // namespace polarig::daemon
