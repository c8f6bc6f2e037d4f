// A mutex with priority inheritance (PTHREAD_PRIO_INHERIT), for locks the
// real-time take thread shares with normal threads: a normal thread holding
// it is raised to the waiter's priority until it unlocks, so the take thread
// never waits for a scheduler slice of some other thread (priority
// inversion: milliseconds on a loaded machine). Same interface as std::mutex
// (use std::lock_guard / std::unique_lock; with a condition variable, use
// std::condition_variable_any). Thread-safety: thread-safe.
#pragma once

#include <pthread.h>

namespace polarig {

class PiMutex {
 public:
  PiMutex();
  ~PiMutex();
  PiMutex(const PiMutex&) = delete;
  PiMutex& operator=(const PiMutex&) = delete;

  void lock();
  void unlock();
  bool try_lock();

 private:
  pthread_mutex_t mutex_;
};

}  // namespace polarig
