// The `slurm` reconstruction runner: each complete take becomes one Slurm job
// array, one task per camera running `polarig reconstruct TAKE --camera ID`
// on a cluster node, then, when every camera succeeded and the take has
// geometry to make, one job running `polarig reconstruct TAKE --geometry-only`
// (docs/deploy.md "Reconstruction on a Slurm cluster").
//
// - Submission (sbatch, with the config's partition, account, time limit,
//   cpus, memory and extra arguments) and following (scontrol show job, which
//   answers for MinJobAge after a job ends; then sacct where accounting is on;
//   then the take's recon/<camera>/recon.json) run on one thread of the
//   runner's own, so submit() never blocks on the scheduler.
// - A camera task that fails is resubmitted (only the failed cameras, as a new
//   array) up to max_retries times; then the take's qc says "failed" with the
//   job ids and the last lines of each failed task's log. The geometry job is
//   retried the same way; when it fails for good the maps stay done and the
//   event's "geometry" says why, as with the local runner.
// - The take's qc in take.json says what is in flight ({state: "pending",
//   runner: "slurm", jobs, attempts, ...}); a polarigd restarted finds those
//   takes again under the storage root and keeps following their jobs.
// - A take whose take.json disappears (deleted) has its jobs cancelled (scancel).
// - The storage root must be the same directory on the nodes (NFS or the
//   like): a probe job checks it at start, and until it passes no take is
//   submitted; when it fails, takes are skipped with the reason in their qc.
// Thread-safety: thread-safe.
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <filesystem>
#include <map>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/config/rig_config.h"
#include "reconstruction_runner.h"

namespace polarig::daemon {

// One command run to its end (or killed at its deadline), no shell involved.
struct CommandResult {
  int exit_code = -1;  // -1: could not start, or killed at the deadline
  bool timed_out = false;
  std::string out, err;
};
// `cancel` set: the command is killed within 200 ms. Thread-safety: reentrant.
CommandResult runCommand(const std::vector<std::string>& argv, std::chrono::milliseconds deadline,
                         const std::atomic<bool>* cancel = nullptr);

// The state of one array task as the scheduler reports it.
struct SlurmTaskState {
  std::string state;   // PENDING, RUNNING, COMPLETED, FAILED, CANCELLED, TIMEOUT, ...
  int exit_code = 0;   // the task's exit status (ExitCode=N:signal)
  bool terminal() const;
  bool succeeded() const { return state == "COMPLETED" && exit_code == 0; }
};
// `scontrol show job -o` output of one array job: task index -> state. A
// pending array not yet split ("ArrayTaskId=0-3") gives every index PENDING.
std::map<int, SlurmTaskState> parseScontrolJobs(const std::string& text);
// `sacct -n -P -X -j JOB -o JobID,State,ExitCode` output: task index -> state;
// a job that is not an array ("123|COMPLETED|0:0") is index 0, a pending
// array remainder ("123_[0-3]") gives each index.
std::map<int, SlurmTaskState> parseSacctJobs(const std::string& text);

// The `polarig reconstruct` options that make a task's maps those polarigd's
// own worker would make under `cfg` (the normal filters it sets).
std::vector<std::string> reconstructFlags(const config::RigConfig& cfg);

class SlurmRunner final : public ReconstructionRunner {
 public:
  // `cli_flags`: the reconstruction options every task passes to
  // `polarig reconstruct` (normal filters), so results match `local`.
  SlurmRunner(config::SlurmOptions options, std::filesystem::path storage_root,
              std::vector<std::string> cli_flags, std::size_t queue_bound, Publish publish, RecordQc record_qc);
  ~SlurmRunner() override;

  // Starts the follow thread: first the storage probe job, then the takes a
  // previous polarigd left in flight, then new submissions.
  void start();
  std::string name() const override { return "slurm"; }
  void submit(const std::string& take_id, const std::filesystem::path& take_dir) override;
  // Stops following; jobs on the cluster keep running, and the next polarigd
  // finds them again from take.json.
  void stop() override;
  nlohmann::json counters() const override;

 private:
  struct Take {
    std::string take_id;
    std::filesystem::path dir;
    std::vector<std::string> cameras;      // every camera of the take, array index order
    std::map<std::string, int> attempts;   // per camera, submissions so far
    std::vector<std::string> done;         // cameras reconstructed
    std::vector<std::string> job_ids;      // every array job submitted for the take
    std::string job_id;                    // the array in flight
    std::vector<int> indices;              // its task indices (into cameras)
    double started_unix = 0;               // first submission, for "seconds"
    // After every camera succeeded: the geometry job (docs/deploy.md).
    bool geometry_phase = false;
    double maps_seconds = 0;                  // first submission to the last camera done
    std::string geometry_job_id;              // in flight
    std::vector<std::string> geometry_job_ids;
    int geometry_attempts = 0;
    double geometry_submitted_unix = 0;       // the job in flight, for the files' verdict
  };

  void run();
  void probeStorage();
  void resumeTakes();
  void submitTake(Take& t, const std::vector<int>& indices);
  void poll(Take& t, bool& finished);
  // Every camera's task succeeded: the geometry job, or the end of the take.
  void mapsDone(Take& t, bool& finished);
  // nullopt: submitted (or cut short by shutdown); else why sbatch failed.
  std::optional<std::string> submitGeometry(Take& t);
  void pollGeometry(Take& t, bool& finished);
  // The take's maps are complete; `geometry` is the event's member.
  void finish(Take& t, const nlohmann::json& geometry);
  void fail(Take& t, const std::string& reason, const std::string& message, const nlohmann::json& extra = {});
  void recordPending(const Take& t);
  std::string tool(const std::string& name) const;
  // sbatch and the options every job of a take shares, then `extra`.
  std::vector<std::string> sbatchArgs(const Take& t, const std::string& job_name, const std::string& output) const;
  std::optional<std::map<int, SlurmTaskState>> jobStates(const std::string& job_id);
  std::string logTail(const Take& t, const std::string& job_id, int index) const;

  const config::SlurmOptions options_;
  const std::filesystem::path storage_root_;
  const std::vector<std::string> cli_flags_;
  const std::size_t bound_;
  Publish publish_;
  RecordQc record_qc_;

  mutable std::mutex mutex_;
  std::condition_variable cv_;
  std::deque<Take> incoming_;
  bool stopping_ = false;
  std::atomic<bool> cancel_{false};  // stop(): commands in flight are killed
  // Set once by the probe: empty = shared; else why not.
  std::optional<std::string> storage_problem_;
  bool probed_ = false;
  std::uint64_t completed_ = 0, failed_ = 0, skipped_ = 0, retries_ = 0, jobs_submitted_ = 0, resumed_ = 0;
  std::uint64_t geometry_jobs_ = 0, geometry_failed_ = 0, duplicates_ = 0;
  std::size_t following_ = 0;
  std::thread thread_;
};

}  // namespace polarig::daemon
