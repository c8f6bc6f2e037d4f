#include "rig_lock.h"

#include <cstdio>
#include <random>

namespace polarig::daemon {

namespace {

std::string randomHex(int bytes) {
  std::random_device rd;
  std::string s;
  for (int i = 0; i < bytes; ++i) {
    char buf[3];
    std::snprintf(buf, sizeof buf, "%02x", rd() & 0xff);
    s += buf;
  }
  return s;
}

}  // namespace

Result<nlohmann::json> RigLock::acquire(const std::string& owner) {
  std::lock_guard<std::mutex> g(mutex_);
  if (key_) return makeError(ErrorCode::Locked, "locked", "the rig is locked by \"" + owner_ + "\"");
  key_ = randomHex(16);
  owner_ = owner;
  return nlohmann::json{{"lock_key", *key_}, {"owner", owner_}};
}

Result<nlohmann::json> RigLock::release(const std::string& key) {
  std::lock_guard<std::mutex> g(mutex_);
  if (!key_) return makeError(ErrorCode::NotAllowed, "not_locked", "the rig is not locked");
  if (key != *key_) return makeError(ErrorCode::Locked, "locked", "that lock_key does not hold the lock");
  key_.reset();
  owner_.clear();
  return nlohmann::json{{"released", true}};
}

std::optional<Error> RigLock::check(const nlohmann::json& params) const {
  std::lock_guard<std::mutex> g(mutex_);
  if (!key_) return std::nullopt;
  if (params.is_object() && params.contains("lock_key") && params.at("lock_key").is_string() &&
      params.at("lock_key").get<std::string>() == *key_)
    return std::nullopt;
  return makeError(ErrorCode::Locked, "locked",
                   "the rig is locked by \"" + owner_ + "\": pass its lock_key to change anything");
}

std::optional<std::string> RigLock::owner() const {
  std::lock_guard<std::mutex> g(mutex_);
  if (!key_) return std::nullopt;
  return owner_;
}

}  // namespace polarig::daemon
