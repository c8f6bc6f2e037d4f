#include "worker.h"

#include <chrono>

#include <spdlog/spdlog.h>

namespace polarig::daemon {

Worker::Worker() : thread_([this] { run(); }) {}

Worker::~Worker() { stop(); }

std::uint64_t Worker::postAt(TimeNs deadline, std::function<void()> task) {
  std::lock_guard<std::mutex> g(mutex_);
  if (stopping_) return 0;
  const std::uint64_t id = next_id_++;
  tasks_.emplace(deadline, std::make_pair(id, std::move(task)));
  cv_.notify_one();
  return id;
}

void Worker::cancel(std::uint64_t id) {
  std::lock_guard<std::mutex> g(mutex_);
  for (auto it = tasks_.begin(); it != tasks_.end(); ++it)
    if (it->second.first == id) {
      tasks_.erase(it);
      return;
    }
}

void Worker::stop() {
  {
    std::lock_guard<std::mutex> g(mutex_);
    if (stopping_ && !thread_.joinable()) return;
    stopping_ = true;
    cv_.notify_one();
  }
  if (thread_.joinable()) thread_.join();
}

void Worker::run() {
  std::unique_lock<std::mutex> lock(mutex_);
  while (true) {
    const TimeNs now = SteadyClock::instance().now();
    if (!tasks_.empty() && tasks_.begin()->first <= now) {
      auto task = std::move(tasks_.begin()->second.second);
      tasks_.erase(tasks_.begin());
      lock.unlock();
      try {
        task();
      } catch (const std::exception& e) {
        spdlog::error("internal: background task threw: {}", e.what());
      }
      lock.lock();
      continue;
    }
    if (stopping_) {
      // Tasks due later (time-outs) are moot once the daemon stops.
      tasks_.clear();
      return;
    }
    if (tasks_.empty())
      cv_.wait(lock);
    else
      cv_.wait_for(lock, std::chrono::nanoseconds(tasks_.begin()->first - now));
  }
}

}  // namespace polarig::daemon
