// One background thread running posted tasks, now or at a deadline. The
// capture service uses it for work that must not run on the sequencer or I/O
// threads: finishing a take, advancing the queue, capture.wait time-outs.
// Thread-safety: thread-safe.
#pragma once

#include <condition_variable>
#include <functional>
#include <map>
#include <mutex>
#include <thread>

#include "polarig/common/clock.h"

namespace polarig::daemon {

class Worker {
 public:
  Worker();
  ~Worker();
  // Returns 0 (and drops the task) once stopped.
  std::uint64_t post(std::function<void()> task) { return postAt(0, std::move(task)); }
  // Runs `task` at or after `deadline` (SteadyClock time). Returns an id for cancel().
  std::uint64_t postAt(TimeNs deadline, std::function<void()> task);
  void cancel(std::uint64_t id);
  // Runs everything due now, then stops the thread. Later posts are dropped.
  void stop();

 private:
  void run();
  std::mutex mutex_;
  std::condition_variable cv_;
  std::multimap<TimeNs, std::pair<std::uint64_t, std::function<void()>>> tasks_;
  std::uint64_t next_id_ = 1;
  bool stopping_ = false;
  std::thread thread_;
};

}  // namespace polarig::daemon
