// A scripted GpioLines: chips and lines in memory, every call recorded with
// its CLOCK_MONOTONIC time, edges scheduled to "arrive" at a given time, and
// faults (missing chip, busy line, vanished chip, failing set) on request.
// Waits really wait (until the edge or the timeout), so deadlines are real.
#pragma once

#include <cerrno>
#include <deque>
#include <map>
#include <mutex>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "polarig/drivers/gpio/gpio_lines.h"

namespace polarig::drivers::gpio::testing {

struct MockCall {
  std::string op;  // "set", "wait", "read", "request_output", "request_edges", ...
  int handle = -1;
  long long value = 0;  // set: the value; wait: the timeout in ns; request: the offset
  TimeNs t_begin = 0;
  TimeNs t_end = 0;
};

class MockGpioLines final : public GpioLines {
 public:
  struct Chip {
    unsigned num_lines = 32;
    bool present = true;
    std::string label = "mock";
  };
  struct Line {
    std::string chip;
    unsigned offset = 0;
    bool output = false;
    bool active_low = false;
    int value = 0;
  };
  struct PendingEdge {
    TimeNs arrives_ns;  // when the kernel would have queued it (monotonic)
    GpioEdgeEvent event;
  };

  MockGpioLines() { calls_.reserve(8192); }  // no reallocation inside timed calls

  // --- scripting ---
  void addChip(const std::string& name, unsigned num_lines = 32) {
    chips_[name] = Chip{num_lines, true, "mock"};
  }
  void setBusy(const std::string& chip, unsigned offset) { busy_.insert({chip, offset}); }
  void vanish(const std::string& chip) { chips_.at(chip).present = false; }
  void reappear(const std::string& chip) { chips_.at(chip).present = true; }
  // The next `count` setValue calls fail with -err.
  void failSets(int err, int count) { failSetsAfter(0, err, count); }
  // Lets `skip` setValue calls through, then fails the next `count`.
  void failSetsAfter(int skip, int err, int count) {
    set_skip_ = skip;
    set_errno_ = err;
    set_failures_left_ = count;
  }
  // Kernel timestamps on CLOCK_REALTIME (Linux before 5.7) instead of monotonic.
  void useRealtimeTimestamps(bool on) { realtime_events_ = on; }
  static constexpr TimeNs kRealtimeOffset =
      1'765'000'000LL * kSecond;  // a 2025 epoch time minus boot
  // An edge on (chip, offset) that the kernel stamps at `at_ns` (monotonic)
  // and queues then.
  void scheduleEdge(const std::string& chip, unsigned offset, TimeNs at_ns, bool rising = true) {
    std::lock_guard<std::mutex> g(mutex_);
    GpioEdgeEvent ev{realtime_events_ ? at_ns + kRealtimeOffset : at_ns, rising};
    edges_[{chip, offset}].push_back(PendingEdge{at_ns, ev});
  }

  // --- inspection ---
  std::vector<MockCall> calls() const {
    std::lock_guard<std::mutex> g(mutex_);
    return calls_;
  }
  std::vector<MockCall> callsOf(const std::string& op) const {
    std::vector<MockCall> out;
    for (const MockCall& c : calls())
      if (c.op == op) out.push_back(c);
    return out;
  }
  void clearCalls() {
    std::lock_guard<std::mutex> g(mutex_);
    calls_.clear();
  }
  // The line handle requested for (chip, offset), or -1.
  int handleOf(const std::string& chip, unsigned offset) const {
    for (const auto& [h, l] : lines_)
      if (l.chip == chip && l.offset == offset) return h;
    return -1;
  }
  const Line* line(const std::string& chip, unsigned offset) const {
    for (const auto& [h, l] : lines_)
      if (l.chip == chip && l.offset == offset) return &l;
    return nullptr;
  }
  std::size_t openLines() const { return lines_.size(); }
  std::size_t openChips() const { return open_chips_.size(); }
  int requests() const { return requests_; }

  // --- GpioLines ---
  int openChip(const std::string& chip) override {
    record("open_chip", -1, 0, now());
    auto it = chips_.find(chip);
    if (it == chips_.end() || !it->second.present) return -ENOENT;
    const int h = next_++;
    open_chips_[h] = chip;
    return h;
  }
  void closeChip(Handle chip) override {
    record("close_chip", chip, 0, now());
    for (auto it = lines_.begin(); it != lines_.end();) {
      if (line_chip_[it->first] == chip) {
        line_chip_.erase(it->first);
        it = lines_.erase(it);
      } else {
        ++it;
      }
    }
    open_chips_.erase(chip);
  }
  int numLines(Handle chip) override {
    auto it = open_chips_.find(chip);
    if (it == open_chips_.end()) return -EBADF;
    if (!chips_.at(it->second).present) return -ENODEV;
    return static_cast<int>(chips_.at(it->second).num_lines);
  }
  int requestOutput(Handle chip, unsigned offset, bool active_low, int initial,
                    const std::string&) override {
    record("request_output", chip, offset, now());
    return request(chip, offset, true, active_low, initial);
  }
  int requestRisingEdges(Handle chip, unsigned offset, bool active_low,
                         const std::string&) override {
    record("request_edges", chip, offset, now());
    return request(chip, offset, false, active_low, 0);
  }
  void releaseLine(Handle line) override {
    lines_.erase(line);
    line_chip_.erase(line);
  }
  int setValue(Handle line, int value) override {
    const TimeNs t0 = now();
    int rc = 0;
    auto it = lines_.find(line);
    if (it == lines_.end()) {
      rc = -EBADF;
    } else if (!chips_.at(it->second.chip).present) {
      rc = -ENODEV;
    } else if (set_failures_left_ > 0 && set_skip_-- <= 0) {
      set_failures_left_--;
      rc = -set_errno_;
    }
    if (rc == 0) it->second.value = value;
    record("set", line, value, t0);
    return rc;
  }
  int waitEdge(Handle line, TimeNs timeout_ns) override {
    const TimeNs t0 = now();
    const TimeNs until = t0 + std::max<TimeNs>(0, timeout_ns);
    int rc = 0;
    auto it = lines_.find(line);
    if (it == lines_.end()) {
      rc = -EBADF;
    } else {
      const auto key = std::make_pair(it->second.chip, it->second.offset);
      for (;;) {
        if (!chips_.at(key.first).present) {
          rc = -ENODEV;
          break;
        }
        TimeNs next = -1;
        {
          std::lock_guard<std::mutex> g(mutex_);
          auto q = edges_.find(key);
          if (q != edges_.end() && !q->second.empty()) next = q->second.front().arrives_ns;
        }
        const TimeNs t = now();
        if (next >= 0 && next <= t) {
          rc = 1;
          break;
        }
        if (t >= until) break;
        const TimeNs wake = next >= 0 ? std::min(next, until) : until;
        std::this_thread::sleep_for(
            std::chrono::nanoseconds(std::min<TimeNs>(wake - t, kMillisecond)));
      }
    }
    record("wait", line, timeout_ns, t0);
    return rc;
  }
  int readEdge(Handle line, GpioEdgeEvent& out) override {
    const TimeNs t0 = now();
    auto it = lines_.find(line);
    if (it == lines_.end()) return -EBADF;
    if (!chips_.at(it->second.chip).present) return -ENODEV;
    std::lock_guard<std::mutex> g(mutex_);
    auto q = edges_.find({it->second.chip, it->second.offset});
    // The real read blocks when nothing is queued; the back end must never
    // ask then, so the mock says so loudly.
    if (q == edges_.end() || q->second.empty() || q->second.front().arrives_ns > t0)
      return -EWOULDBLOCK;
    out = q->second.front().event;
    q->second.pop_front();
    calls_.push_back(MockCall{"read", line, 0, t0, now()});
    return 0;
  }
  bool chipPresent(const std::string& chip) override {
    auto it = chips_.find(chip);
    return it != chips_.end() && it->second.present;
  }
  TimeNs realtimeNow() override { return now() + kRealtimeOffset; }
  int listChips(std::vector<GpioChipInfo>& out) override {
    out.clear();
    for (const auto& [name, c] : chips_) {
      if (!c.present) continue;
      GpioChipInfo info{name, c.label, "/dev/" + name, c.num_lines, {}};
      for (unsigned i = 0; i < c.num_lines; ++i) {
        GpioLineInfo li;
        li.offset = i;
        li.name = "L" + std::to_string(i);
        if (const Line* l = line(name, i)) {
          li.used = true;
          li.consumer = "polarig";
          li.output = l->output;
          li.active_low = l->active_low;
        }
        info.lines.push_back(li);
      }
      out.push_back(std::move(info));
    }
    return 0;
  }

 private:
  static TimeNs now() { return SteadyClock::instance().now(); }
  void record(const std::string& op, int h, long long v, TimeNs t0) {
    std::lock_guard<std::mutex> g(mutex_);
    calls_.push_back(MockCall{op, h, v, t0, now()});
  }
  int request(Handle chip, unsigned offset, bool output, bool active_low, int initial) {
    auto it = open_chips_.find(chip);
    if (it == open_chips_.end()) return -EBADF;
    const Chip& c = chips_.at(it->second);
    if (!c.present) return -ENODEV;
    if (offset >= c.num_lines) return -EINVAL;
    if (busy_.count({it->second, offset}) != 0 || handleOf(it->second, offset) >= 0) return -EBUSY;
    const int h = next_++;
    lines_[h] = Line{it->second, offset, output, active_low, initial};
    line_chip_[h] = chip;
    requests_++;
    return h;
  }

  mutable std::mutex mutex_;
  std::map<std::string, Chip> chips_;
  std::set<std::pair<std::string, unsigned>> busy_;
  std::map<int, std::string> open_chips_;
  std::map<int, Line> lines_;
  std::map<int, int> line_chip_;
  std::map<std::pair<std::string, unsigned>, std::deque<PendingEdge>> edges_;
  std::vector<MockCall> calls_;
  int next_ = 1;
  int requests_ = 0;
  int set_errno_ = 0;
  int set_skip_ = 0;
  int set_failures_left_ = 0;
  bool realtime_events_ = false;
};

}  // namespace polarig::drivers::gpio::testing
