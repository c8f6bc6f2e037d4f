#include "take_results.h"

namespace polarig::daemon {

nlohmann::json TakeResults::find(const std::string& take_id) const {
  std::lock_guard<std::mutex> g(mutex_);
  auto it = results_.find(take_id);
  return it == results_.end() ? nlohmann::json() : it->second;
}

std::uint64_t TakeResults::wait(const std::string& take_id, Answer answer) {
  std::lock_guard<std::mutex> g(mutex_);
  const std::uint64_t key = next_key_++;
  waiters_.emplace(take_id, std::make_pair(key, std::move(answer)));
  return key;
}

Answer TakeResults::timedOut(const std::string& take_id, std::uint64_t key) {
  std::lock_guard<std::mutex> g(mutex_);
  auto [b, e] = waiters_.equal_range(take_id);
  for (auto it = b; it != e; ++it)
    if (it->second.first == key) {
      Answer a = std::move(it->second.second);
      waiters_.erase(it);
      return a;
    }
  return {};
}

std::vector<Answer> TakeResults::ended(const std::string& take_id, nlohmann::json result) {
  std::lock_guard<std::mutex> g(mutex_);
  if (results_.find(take_id) == results_.end()) order_.push_back(take_id);
  results_[take_id] = std::move(result);
  while (order_.size() > kept_) {
    results_.erase(order_.front());
    order_.pop_front();
  }
  std::vector<Answer> out;
  auto [b, e] = waiters_.equal_range(take_id);
  for (auto it = b; it != e; ++it) out.push_back(std::move(it->second.second));
  waiters_.erase(b, e);
  return out;
}

void TakeResults::setQc(const std::string& take_id, const nlohmann::json& qc) {
  std::lock_guard<std::mutex> g(mutex_);
  if (auto it = results_.find(take_id); it != results_.end()) it->second["qc"] = qc;
}

std::size_t TakeResults::waiting() const {
  std::lock_guard<std::mutex> g(mutex_);
  return waiters_.size();
}

}  // namespace polarig::daemon
