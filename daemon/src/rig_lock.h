// The rig lock of PROTOCOL.md "lock": one owner at a time holds a random key
// that every mutating call must present. In memory only (it survives the
// connection that took it, not a daemon restart). Checked on the I/O thread
// for every mutating call, so it has its own small lock and never waits.
// Thread-safety: thread-safe.
#pragma once

#include <mutex>
#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"

namespace polarig::daemon {

class RigLock {
 public:
  // {lock_key, owner}; -32004 locked while any lock is held (also for the same owner).
  Result<nlohmann::json> acquire(const std::string& owner);
  // {released: true}; -32001 not_locked; -32004 locked for a wrong key.
  Result<nlohmann::json> release(const std::string& key);
  // An error if a mutating call with these params may not run.
  std::optional<Error> check(const nlohmann::json& params) const;
  std::optional<std::string> owner() const;

 private:
  mutable std::mutex mutex_;
  std::optional<std::string> key_;
  std::string owner_;
};

}  // namespace polarig::daemon
