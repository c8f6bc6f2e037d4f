// The `local` reconstruction runner: reconstructs complete takes in the background. One thread at SCHED_IDLE (it
// and the library's own threads, which inherit the policy, get only the CPU
// that capture leaves unused, so reconstruction never slows a take), fed by a
// bounded queue: when it falls behind, capture goes on, waiting takes are
// reconstructed in order, and a take that finds the queue full is skipped,
// counted and reported (`polarig reconstruct` can do it later).
// Thread-safety: thread-safe.
#pragma once

#include <atomic>
#include <condition_variable>
#include <deque>
#include <filesystem>
#include <functional>
#include <mutex>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/reconstruction/reconstruct.h"
#include "reconstruction_runner.h"

namespace polarig::daemon {

class ReconstructionWorker final : public ReconstructionRunner {
 public:
  // `options` (motion threshold, normal filters) is used for every take;
  // `geometry_pairs` (reference, other) for its geometry (empty: nearest by baseline).
  ReconstructionWorker(std::size_t queue_bound, reconstruction::ReconOptions options, Publish publish,
                       RecordQc record_qc = {},
                       std::vector<std::pair<std::string, std::string>> geometry_pairs = {});
  ~ReconstructionWorker() override;

  std::string name() const override { return "local"; }
  void submit(const std::string& take_id, const std::filesystem::path& take_dir) override;
  // Cancels the take in progress at its next step (its recon/ stays as it
  // was; its qc says "skipped", reason "shutdown") and lifts the worker out
  // of SCHED_IDLE so that step comes soon even on a busy machine; takes
  // still waiting are left for `polarig reconstruct`, counted as skipped.
  void stop() override;
  // reconstructions_{waiting, completed, failed, skipped}
  nlohmann::json counters() const override;

 private:
  struct Job {
    std::string take_id;
    std::filesystem::path dir;
  };
  void run();
  void recordQc(const Job& job, const nlohmann::json& qc);

  const std::size_t bound_;
  const reconstruction::ReconOptions options_;
  Publish publish_;
  RecordQc record_qc_;
  const std::vector<std::pair<std::string, std::string>> geometry_pairs_;
  mutable std::mutex mutex_;
  std::condition_variable cv_;
  std::deque<Job> jobs_;
  bool stopping_ = false;
  std::atomic<bool> cancel_{false};  // the take in progress stops at its next step
  bool busy_ = false;
  // Written under mutex_, read without it (counters()).
  std::atomic<std::uint64_t> waiting_{0};  // queued + the one in progress
  std::atomic<std::uint64_t> completed_{0}, failed_{0}, skipped_{0};
  std::thread thread_;
};

}  // namespace polarig::daemon
