#include "polarig/common/clock.h"

#include <chrono>
#include <cstdio>
#include <ctime>
#include <thread>

namespace polarig {

std::string isoUtc(std::chrono::system_clock::time_point t) {
  const auto ms = std::chrono::duration_cast<std::chrono::milliseconds>(t.time_since_epoch()).count();
  const std::time_t secs = static_cast<std::time_t>(ms / 1000);
  std::tm tm{};
  gmtime_r(&secs, &tm);
  char buf[48];
  std::snprintf(buf, sizeof buf, "%04d-%02d-%02dT%02d:%02d:%02d.%03dZ", tm.tm_year + 1900,
                tm.tm_mon + 1, tm.tm_mday, tm.tm_hour, tm.tm_min, tm.tm_sec,
                static_cast<int>(ms % 1000));
  return buf;
}

void Clock::sleepUntil(TimeNs deadline) {
  PiMutex m;
  std::condition_variable_any cv;
  std::unique_lock<PiMutex> lock(m);
  waitUntil(lock, cv, deadline, [] { return false; });
}

TimeNs SteadyClock::now() const {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<TimeNs>(ts.tv_sec) * kSecond + ts.tv_nsec;
}

SteadyClock& SteadyClock::instance() {
  static SteadyClock clock;
  return clock;
}

bool SteadyClock::waitUntil(std::unique_lock<PiMutex>& lock, std::condition_variable_any& cv,
                            TimeNs deadline, const std::function<bool()>& ready) {
  // The kernel wakes a sleeper tens to hundreds of microseconds late; sleep
  // until kSpin before the deadline, then spin (dropping the lock) for the rest.
  constexpr TimeNs kSpin = 300 * kMicrosecond;
  while (!ready()) {
    const TimeNs t = now();
    if (t >= deadline) return ready();
    if (deadline - t > kSpin) {
      const auto wake = std::chrono::steady_clock::now() + std::chrono::nanoseconds(deadline - t - kSpin);
      cv.wait_until(lock, wake);
    } else {
      lock.unlock();
      std::this_thread::yield();
      lock.lock();
    }
  }
  return true;
}

ManualClock::ManualClock(TimeNs start, int real_time_guard_ms) : now_(start), guard_ms_(real_time_guard_ms) {}

TimeNs ManualClock::now() const {
  std::lock_guard<std::mutex> g(mutex_);
  return now_;
}

bool ManualClock::waitUntil(std::unique_lock<PiMutex>& lock, std::condition_variable_any& cv,
                            TimeNs deadline, const std::function<bool()>& ready) {
  {
    std::lock_guard<std::mutex> g(mutex_);
    cvs_.insert(&cv);
    ++waiters_;
  }
  const auto guard = std::chrono::steady_clock::now() + std::chrono::milliseconds(guard_ms_);
  bool ok = false;
  while (true) {
    if (ready()) {
      ok = true;
      break;
    }
    if (now() >= deadline) break;
    if (std::chrono::steady_clock::now() >= guard) {
      ok = ready();
      break;
    }
    // Short real-time slices: advance() cannot take the waiter's mutex, so a
    // notify may fall between the checks above and the wait; a slice bounds
    // that lost wake-up to 1 ms.
    cv.wait_for(lock, std::chrono::milliseconds(1));
  }
  std::lock_guard<std::mutex> g(mutex_);
  cvs_.erase(&cv);
  --waiters_;
  return ok;
}

void ManualClock::advance(TimeNs delta) {
  {
    std::lock_guard<std::mutex> g(mutex_);
    now_ += delta;
  }
  notifyAll();
}

void ManualClock::set(TimeNs t) {
  {
    std::lock_guard<std::mutex> g(mutex_);
    now_ = t;
  }
  notifyAll();
}

int ManualClock::waiters() const {
  std::lock_guard<std::mutex> g(mutex_);
  return waiters_;
}

void ManualClock::notifyAll() {
  std::lock_guard<std::mutex> g(mutex_);
  for (auto* cv : cvs_) cv->notify_all();
}

}  // namespace polarig
