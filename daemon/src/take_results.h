// What capture.wait answers from memory: the results of the last `kept`
// ended takes (older ones the caller reads from their take.json) and the
// callers still waiting for a take in progress, each answered exactly once:
// by the take's end or by its time-out, whichever comes first.
// Thread-safety: thread-safe. The capture service calls it under its own
// lock where "has the take ended?" and "wait for it" must be one step.
#pragma once

#include <cstdint>
#include <deque>
#include <map>
#include <mutex>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "command_queue.h"  // Answer

namespace polarig::daemon {

class TakeResults {
 public:
  explicit TakeResults(std::size_t kept = 1024) : kept_(kept) {}

  // The result of an ended take still in memory, or null.
  nlohmann::json find(const std::string& take_id) const;
  // Registers `answer` for the take; the key names it for timedOut().
  std::uint64_t wait(const std::string& take_id, Answer answer);
  // Removes the waiter `key` and returns it, or an empty Answer when the
  // take's end already answered it.
  Answer timedOut(const std::string& take_id, std::uint64_t key);
  // Records the take's result (forgetting the oldest beyond `kept`) and
  // returns its waiters, removed, for the caller to answer.
  std::vector<Answer> ended(const std::string& take_id, nlohmann::json result);
  // The reconstruction's verdict, which arrives after the take ended.
  void setQc(const std::string& take_id, const nlohmann::json& qc);
  std::size_t waiting() const;

 private:
  const std::size_t kept_;
  mutable std::mutex mutex_;
  std::map<std::string, nlohmann::json> results_;
  std::deque<std::string> order_;
  std::multimap<std::string, std::pair<std::uint64_t, Answer>> waiters_;
  std::uint64_t next_key_ = 1;
};

}  // namespace polarig::daemon
