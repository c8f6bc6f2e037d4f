// `reconstruction.submit {path}` (Ext): hands a complete take on disk to the
// daemon's reconstruction runner (local worker or Slurm), as if it had just
// been captured; its outcome comes as reconstruction.completed/failed and in
// take.json qc. For batch reprocessing (`polarig reconstruct --session DIR
// --runner slurm`) and the console. Only takes under the storage root.
#pragma once

#include <filesystem>

#include "polarig/protocol/server.h"
#include "reconstruction_runner.h"

namespace polarig::daemon {

// `runner` null: the method answers -32001 not_enabled (reconstruction.after_take is off).
void registerReconstructionMethods(protocol::Server& server, ReconstructionRunner* runner,
                                   std::filesystem::path storage_root);

}  // namespace polarig::daemon
