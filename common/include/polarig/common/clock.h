// Monotonic time for everything that schedules or timestamps. The sequencer and
// the simulated devices take a Clock& so that tests can run on a ManualClock.
// Thread-safety: thread-safe.
#pragma once

#include <condition_variable>
#include <cstdint>
#include <functional>
#include <mutex>
#include <set>
#include <string>
#include <chrono>

#include "polarig/common/pi_mutex.h"

namespace polarig {

using TimeNs = std::int64_t;  // nanoseconds on CLOCK_MONOTONIC (or manual time)

constexpr TimeNs kMillisecond = 1'000'000;
constexpr TimeNs kMicrosecond = 1'000;
constexpr TimeNs kSecond = 1'000'000'000;

// "2026-12-12T14:38:00.123Z": UTC wall-clock time to the millisecond, the one
// format of times in files and events.
std::string isoUtc(std::chrono::system_clock::time_point t);

inline TimeNs msToNs(double ms) { return static_cast<TimeNs>(ms * 1e6); }
inline double nsToMs(TimeNs ns) { return static_cast<double>(ns) / 1e6; }

class Clock {
 public:
  virtual ~Clock() = default;
  virtual TimeNs now() const = 0;

  // Blocks on `cv` (whose mutex `lock` holds) until `ready()` is true or
  // now() >= deadline. Returns ready(). Spurious wake-ups are handled here.
  // The mutex is a PiMutex: whoever waits here may be the real-time take
  // thread, and the threads that wake it (frame delivery, requests) run at
  // normal priority, so the lock they share must not invert priorities.
  virtual bool waitUntil(std::unique_lock<PiMutex>& lock, std::condition_variable_any& cv,
                         TimeNs deadline, const std::function<bool()>& ready) = 0;

  // Sleeps until `deadline` with no condition.
  void sleepUntil(TimeNs deadline);
};

// CLOCK_MONOTONIC. waitUntil sleeps on the condition variable until shortly
// before the deadline and spins the rest, so deadlines are met to tens of
// microseconds rather than the scheduler's slack.
class SteadyClock final : public Clock {
 public:
  TimeNs now() const override;
  bool waitUntil(std::unique_lock<PiMutex>& lock, std::condition_variable_any& cv, TimeNs deadline,
                 const std::function<bool()>& ready) override;
  static SteadyClock& instance();
};

// Time moves only when a test calls advance() or set(). Waiters wake on every
// change of time. A waiter whose deadline never comes would hang a test, so
// each wait also gives up after `real_time_guard_ms` of real time.
class ManualClock final : public Clock {
 public:
  explicit ManualClock(TimeNs start = 0, int real_time_guard_ms = 10'000);
  TimeNs now() const override;
  bool waitUntil(std::unique_lock<PiMutex>& lock, std::condition_variable_any& cv, TimeNs deadline,
                 const std::function<bool()>& ready) override;
  void advance(TimeNs delta);
  void set(TimeNs t);
  // Number of threads currently blocked in waitUntil (lets a test step time
  // only once the code under test is waiting).
  int waiters() const;

 private:
  void notifyAll();
  mutable std::mutex mutex_;
  TimeNs now_;
  int guard_ms_;
  int waiters_ = 0;
  std::set<std::condition_variable_any*> cvs_;
};

}  // namespace polarig
