#include "reconstruction_methods.h"

#include <fstream>

#include "params.h"

namespace polarig::daemon {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

Result<json> submitTake(ReconstructionRunner* runner, const fs::path& root, const json& params) {
  auto path = needString(params, "path");
  if (!path) return std::move(path).error();
  if (!runner)
    return makeError(ErrorCode::NotAllowed, "not_enabled",
                     "this polarigd does not reconstruct (reconstruction.after_take is false)");
  std::error_code ec;
  const fs::path dir = fs::weakly_canonical(path.value(), ec);
  const fs::path base = fs::weakly_canonical(root, ec);
  const auto rel = dir.lexically_relative(base);
  if (rel.empty() || *rel.begin() == "..")
    return paramError("path", "outside_storage", path.value() + " is not under the storage root " + base.string());
  std::ifstream in(dir / "take.json");
  if (!in) return makeError(ErrorCode::NotFound, "no_such_take", "no take.json in " + dir.string());
  const json m = json::parse(in, nullptr, false);
  if (m.is_discarded() || !m.is_object())
    return makeError(ErrorCode::Storage, "io_error", (dir / "take.json").string() + " is unreadable");
  if (m.value("status", "") != "complete")
    return makeError(ErrorCode::NotAllowed, "not_complete",
                     "take " + dir.string() + " is \"" + m.value("status", "") + "\", not complete");
  const std::string take_id = m.value("take_id", dir.filename().string());
  runner->submit(take_id, dir);
  return json{{"take_id", take_id}, {"path", dir.string()}, {"runner", runner->name()}, {"queued", true}};
}

}  // namespace

void registerReconstructionMethods(protocol::Server& server, ReconstructionRunner* runner, fs::path storage_root) {
  server.addMethod(
      "reconstruction.submit",
      [runner, root = std::move(storage_root)](protocol::Call& call) {
        json p = call.params;
        p.erase("lock_key");
        auto r = submitTake(runner, root, p);
        if (r) call.reply->result(std::move(r).value());
        else call.reply->error(r.error());
      },
      true);
}

}  // namespace polarig::daemon
