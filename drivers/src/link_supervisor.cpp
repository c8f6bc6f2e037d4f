#include "polarig/drivers/link_supervisor.h"

#include <algorithm>

#include <spdlog/spdlog.h>

namespace polarig::drivers {

LinkSupervisor::LinkSupervisor(std::vector<Device*> devices, LinkSupervisorOptions options,
                               std::function<bool()> may_recover, const Clock& clock)
    : devices_(std::move(devices)), options_(options), may_recover_(std::move(may_recover)), clock_(clock) {
  options_.poll_ns = std::max<TimeNs>(options_.poll_ns, kMillisecond);
  options_.first_retry_ns = std::max<TimeNs>(options_.first_retry_ns, options_.poll_ns);
  options_.max_retry_ns = std::max(options_.max_retry_ns, options_.first_retry_ns);
}

LinkSupervisor::~LinkSupervisor() { stop(); }

void LinkSupervisor::start() {
  std::lock_guard<std::mutex> g(mutex_);
  if (thread_.joinable()) return;
  stop_ = false;
  thread_ = std::thread([this] { run(); });
}

void LinkSupervisor::stop() {
  {
    std::lock_guard<std::mutex> g(mutex_);
    stop_ = true;
  }
  cv_.notify_all();
  if (thread_.joinable()) thread_.join();
}

void LinkSupervisor::run() {
  std::unique_lock<std::mutex> lk(mutex_);
  while (!stop_) {
    cv_.wait_for(lk, std::chrono::nanoseconds(options_.poll_ns), [&] { return stop_; });
    if (stop_) break;
    lk.unlock();
    checkOnce();
    lk.lock();
  }
}

void LinkSupervisor::checkOnce() {
  const TimeNs now = clock_.now();
  for (Device* d : devices_) {
    Retry& r = retries_[d];
    DeviceState s = d->state();
    if (s == DeviceState::Closed) {
      r = Retry{};
      continue;
    }
    if (s == DeviceState::Ok) {
      if (d->linkUp()) {
        if (r.attempts > 0 || r.lost_since_ns > 0)
          spdlog::info("device {}: back after {:.1f} s ({} reconnect attempts)", d->id(),
                       nsToMs(now - r.lost_since_ns) / 1000.0, r.attempts);
        r = Retry{};
        continue;
      }
      s = d->state();
    }
    if (r.lost_since_ns == 0) {
      r.lost_since_ns = now;
      r.backoff_ns = options_.first_retry_ns;
      r.next_ns = now + r.backoff_ns;
    }
    if (now < r.next_ns) continue;
    if (may_recover_ && !may_recover_()) continue;  // tried again once allowed
    ++r.attempts;
    d->counters().add("reconnect_attempts");
    Status st = d->recover();
    if (st) {
      spdlog::info("device {}: recovered by itself after {:.1f} s ({} attempts)", d->id(),
                   nsToMs(now - r.lost_since_ns) / 1000.0, r.attempts);
      d->counters().add("auto_recoveries");
      r = Retry{};
      continue;
    }
    // Gaps first_retry, 2x, 4x ... up to max_retry, counted from the end of
    // the attempt: a reconnect may itself take a while.
    r.backoff_ns = std::min(r.backoff_ns * 2, options_.max_retry_ns);
    r.next_ns = clock_.now() + r.backoff_ns;
    spdlog::log(r.attempts == 1 ? spdlog::level::warn : spdlog::level::debug,
                "device {} still {}: {}; next attempt in {:.2f} s", d->id(), toString(s), st.error().message,
                nsToMs(r.backoff_ns) / 1000.0);
  }
}

}  // namespace polarig::drivers
