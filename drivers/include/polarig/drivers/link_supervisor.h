// Watches every device's link and brings lost devices back by itself.
//
// A camera is not commanded between triggers, so a lost camera would stay
// `ok` until something asked it; the back ends notice a lost link on their own
// (watchdog, failed call) and say so through disconnected(). The supervisor
// polls that (cheap, never blocking) so the wrapper state, the device.fault
// event and devices.list follow within one poll period, and it retries
// recover() on every device that is not `ok`, with exponential backoff up to
// a bound, for as long as the device stays away. recover() only runs when
// `may_recover` says so (not while a take runs: reconnecting restarts a
// camera's stream under the take's feet).
// Thread-safety: thread-safe; one thread of its own.
#pragma once

#include <condition_variable>
#include <functional>
#include <map>
#include <mutex>
#include <thread>
#include <vector>

#include "polarig/common/clock.h"
#include "polarig/drivers/device.h"

namespace polarig::drivers {

struct LinkSupervisorOptions {
  TimeNs poll_ns = 100 * kMillisecond;        // how often disconnected() is asked
  TimeNs first_retry_ns = 250 * kMillisecond;  // first recover() after a device left `ok`
  TimeNs max_retry_ns = 4 * kSecond;           // backoff doubles up to this, then stays
};

class LinkSupervisor {
 public:
  // `clock` times the backoff (a ManualClock in tests); it must outlive this.
  LinkSupervisor(std::vector<Device*> devices, LinkSupervisorOptions options,
                 std::function<bool()> may_recover, const Clock& clock = SteadyClock::instance());
  ~LinkSupervisor();
  LinkSupervisor(const LinkSupervisor&) = delete;
  LinkSupervisor& operator=(const LinkSupervisor&) = delete;

  void start();
  void stop();  // joins; bounded by one recover() in progress

  // One pass at the clock's now() (what the thread does every poll period);
  // for tests. Not while the thread runs.
  void checkOnce();

 private:
  struct Retry {
    TimeNs next_ns = 0;      // earliest next recover(); 0: not scheduled
    TimeNs backoff_ns = 0;
    TimeNs lost_since_ns = 0;
    int attempts = 0;
  };
  void run();

  std::vector<Device*> devices_;
  LinkSupervisorOptions options_;
  std::function<bool()> may_recover_;
  const Clock& clock_;
  std::map<Device*, Retry> retries_;  // touched by checkOnce only
  std::mutex mutex_;
  std::condition_variable cv_;
  bool stop_ = false;
  std::thread thread_;
};

}  // namespace polarig::drivers
