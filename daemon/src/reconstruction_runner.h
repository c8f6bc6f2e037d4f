// Where complete takes are reconstructed, chosen by the rig config's
// reconstruction.runner: `local` (ReconstructionWorker, a background thread in
// polarigd) or `slurm` (SlurmRunner, a job array per take on a cluster). Every
// runner ends each take it was given the same way: the take's qc in take.json
// and one reconstruction.completed or reconstruction.failed event.
// Thread-safety: thread-safe.
#pragma once

#include <filesystem>
#include <functional>
#include <string>

#include <nlohmann/json.hpp>

namespace polarig::daemon {

// take.json's "qc" of a reconstructed take: the verdict and the per-camera
// fractions an operator acts on, from reconstructTake's metrics (the full
// metrics stay in recon/<camera>/recon.json). Reentrant.
nlohmann::json qcFromMetrics(const nlohmann::json& metrics, double seconds);

class ReconstructionRunner {
 public:
  using Publish = std::function<void(const std::string&, nlohmann::json)>;
  // Stores a take's QC verdict (take.json "qc"), also while it is pending.
  using RecordQc = std::function<void(const std::string& take_id, const std::filesystem::path& take_dir,
                                      const nlohmann::json& qc)>;

  virtual ~ReconstructionRunner() = default;
  virtual std::string name() const = 0;
  // A complete take to reconstruct; never blocks.
  virtual void submit(const std::string& take_id, const std::filesystem::path& take_dir) = 0;
  // Shutdown: stops working or following (what happens to the work in flight
  // is the runner's to say); no event is published after it returns.
  virtual void stop() = 0;
  // reconstructions_{waiting, completed, failed, skipped} and the runner's own.
  virtual nlohmann::json counters() const = 0;
};

}  // namespace polarig::daemon
