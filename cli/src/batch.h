// Batch reprocessing: `polarig reconstruct --session DIR...` (docs/cli.md).
// Internal to the polarig command. Thread-safety: thread-bound.
#pragma once

#include <filesystem>
#include <string>
#include <vector>

#include "context.h"
#include "polarig/reconstruction/reconstruct.h"

namespace polarig::cli {

struct BatchOptions {
  std::vector<std::string> sessions;  // session directories (hold takes/)
  std::string runner = "local";       // "local": here; "slurm": polarigd's runner (reconstruction.submit)
  bool only_missing = false;          // skip takes whose every camera has recon/<camera>/recon.json
  reconstruction::ReconOptions recon; // local runner
  double timeout_s = 3600;            // slurm: how long to wait for the last outcome
};

// Progress on stderr, a line per take; the summary ({takes, reconstructed,
// failed, already_done, not_complete, runner, seconds, results}) as the
// result. Exit 0 all done, 1 some failed, 4 some unfinished at the deadline.
int runReconstructSessions(Context& ctx, const BatchOptions& options);

}  // namespace polarig::cli
