// Trigger "gpio": one output line raised for pulse_width_us per shot, and
// optional exposure-active inputs whose rising edges the kernel timestamps.
#include <algorithm>
#include <cerrno>
#include <map>
#include <set>

#include "gpio_common.h"
#include "polarig/drivers/gpio/backends.h"

namespace polarig::drivers::gpio {
namespace {

constexpr const char* kConsumer = "polarig";
// Edges read per input per call at most: a chattering input cannot hold the
// take thread past its deadline by feeding events faster than they are read.
constexpr int kMaxEventsPerInput = 64;

struct Input {
  std::string name;
  std::string chip;
  unsigned line = 0;
  bool active_low = false;
  std::string field;  // "<where>.params.exposure_inputs[i]"
  int handle = -1;
};

class GpioTrigger final : public TriggerBackend {
 public:
  GpioTrigger(std::string id, std::shared_ptr<GpioLines> lines, std::string chip, unsigned line,
              TimeNs width, bool active_low, std::vector<Input> inputs, std::string where)
      : id_(std::move(id)),
        lines_(std::move(lines)),
        chip_(std::move(chip)),
        line_(line),
        width_(width),
        active_low_(active_low),
        inputs_(std::move(inputs)),
        where_(std::move(where)) {}
  ~GpioTrigger() override { release(); }

  Status open() override {
    release();
    if (Status st = requestAll(); !st) {
      release();
      return st;
    }
    vanished_ = false;
    return {};
  }

  void close() override { release(); }

  Status recover() override { return open(); }

  bool disconnected() const override {
    if (vanished_) return true;
    if (!opened_) return false;
    if (!lines_->chipPresent(chip_)) return true;
    return std::any_of(inputs_.begin(), inputs_.end(),
                       [&](const Input& in) { return !lines_->chipPresent(in.chip); });
  }

  Result<TimeNs> fire() override {
    if (!opened_) return deviceError(id_, "not_open", id_ + ": gpio trigger is not open");
    SteadyClock& clock = SteadyClock::instance();
    // The edge happens somewhere inside the set call. The hold is counted from
    // the call's return, so the pulse is never shorter than configured (a
    // preemption before the raise cannot eat into it); the overrun is the
    // call's return path plus the spin's last clock read.
    const TimeNs t_start = clock.now();
    int rc = lines_->setValue(out_handle_, 1);
    const TimeNs t_raised = clock.now();
    if (rc < 0) return lineFailure(rc, "cannot raise the trigger line");
    holdUntil(t_raised + width_);
    const TimeNs t_lower = clock.now();
    rc = lines_->setValue(out_handle_, 0);
    if (rc < 0 && !isVanished(rc))
      rc = lines_->setValue(out_handle_, 0);  // one retry: never leave it high
    if (rc < 0) return lineFailure(rc, "cannot lower the trigger line (it may be left active)");
    pulses_++;
    const TimeNs width = t_lower - t_raised;  // a lower bound of the width on the pin
    last_width_ns_ = width;
    max_overrun_ns_ = std::max(max_overrun_ns_, width - width_);
    // Best estimate of the edge: the middle of the call that made it.
    return t_start + (t_raised - t_start) / 2;
  }

  Result<std::vector<ExposureEdge>> exposureEdges(TimeNs fired_ns, TimeNs deadline_ns) override {
    std::vector<ExposureEdge> out;
    if (inputs_.empty()) return out;
    if (!opened_) return deviceError(id_, "not_open", id_ + ": gpio trigger is not open");
    SteadyClock& clock = SteadyClock::instance();
    for (const Input& in : inputs_) {
      bool found = false;
      for (int n = 0; n < kMaxEventsPerInput; ++n) {
        // After the first edge only what is already queued is read (extras);
        // before it, wait until the deadline at most.
        const TimeNs timeout = found ? 0 : std::max<TimeNs>(0, deadline_ns - clock.now());
        int rc = lines_->waitEdge(in.handle, timeout);
        if (rc < 0) return inputFailure(rc, in, "waiting for an exposure edge failed");
        if (rc == 0) break;
        GpioEdgeEvent ev;
        rc = lines_->readEdge(in.handle, ev);
        if (rc < 0) return inputFailure(rc, in, "reading an exposure edge failed");
        if (!ev.rising) continue;
        const TimeNs t =
            event_clock_.toMonotonic(ev.timestamp_ns, clock.now(), lines_->realtimeNow());
        if (t < fired_ns || t > deadline_ns) {
          // Before this pulse: it belonged to an earlier one whose collection
          // had ended (or is noise). After the deadline: too late for this one.
          edges_late_++;
          continue;
        }
        if (found) {
          edges_extra_++;
          continue;
        }
        found = true;
        edges_seen_++;
        out.push_back(ExposureEdge{in.name, t});
      }
      if (!found) edges_missing_++;
    }
    return out;
  }

  nlohmann::json info() const override {
    nlohmann::json inputs = nlohmann::json::array();
    for (const Input& in : inputs_)
      inputs.push_back(
          {{"name", in.name}, {"chip", in.chip}, {"line", in.line}, {"active_low", in.active_low}});
    return {{"driver", "libgpiod"},
            {"chip", chip_},
            {"line", line_},
            {"pulse_width_us", static_cast<double>(width_) / 1e3},
            {"active_low", active_low_},
            {"exposure_inputs", inputs},
            {"event_clock", event_clock_.name()}};
  }

  nlohmann::json counters() const override {
    return {{"pulses", pulses_},
            {"edges_seen", edges_seen_},
            {"edges_missing", edges_missing_},
            {"edges_late", edges_late_},
            {"edges_extra", edges_extra_},
            {"last_pulse_width_ns", last_width_ns_},
            {"max_pulse_overrun_ns", max_overrun_ns_}};
  }

 private:
  Result<int> chipHandle(const std::string& chip, const std::string& field) {
    auto it = chips_.find(chip);
    if (it != chips_.end()) return it->second;
    const int h = lines_->openChip(chip);
    if (h < 0)
      return gpioError(id_, h == -ENODEV ? -ENOENT : h, "cannot open GPIO chip \"" + chip + "\"",
                       field);
    chips_[chip] = h;
    return h;
  }

  // Opens the chip and checks the offset exists, with an error naming both.
  Result<int> lineRequest(const std::string& chip, unsigned line, const std::string& chip_field,
                          const std::string& line_field, bool output, bool active_low,
                          const std::string& label) {
    auto ch = chipHandle(chip, chip_field);
    if (!ch) return std::move(ch).error();
    const int n = lines_->numLines(ch.value());
    if (n < 0)
      return gpioError(id_, n, "cannot read the line count of \"" + chip + "\"", chip_field);
    if (line >= static_cast<unsigned>(n)) {
      Error e = deviceError(id_, "no_such_line",
                            id_ + ": " + label + ": line " + std::to_string(line) +
                                " does not exist on \"" + chip + "\" (it has " + std::to_string(n) +
                                " lines, 0.." + std::to_string(n - 1) + ") [" + line_field + "]");
      e.field = line_field;
      return e;
    }
    const int h = output ? lines_->requestOutput(ch.value(), line, active_low, 0, kConsumer)
                         : lines_->requestRisingEdges(ch.value(), line, active_low, kConsumer);
    if (h < 0)
      return gpioError(
          id_, h, label + ": cannot request line " + std::to_string(line) + " of \"" + chip + "\"",
          line_field);
    return h;
  }

  Status requestAll() {
    auto out = lineRequest(chip_, line_, where_ + ".params.chip", where_ + ".params.line", true,
                           active_low_, "trigger output");
    if (!out) return std::move(out).error();
    out_handle_ = out.value();
    for (Input& in : inputs_) {
      auto h = lineRequest(in.chip, in.line, in.field + ".chip", in.field + ".line", false,
                           in.active_low, "exposure input \"" + in.name + "\"");
      if (!h) return std::move(h).error();
      in.handle = h.value();
    }
    opened_ = true;
    return {};
  }

  void release() {
    for (Input& in : inputs_) in.handle = -1;
    out_handle_ = -1;
    // Closing a chip releases its lines.
    for (auto& [name, h] : chips_) lines_->closeChip(h);
    chips_.clear();
    opened_ = false;
  }

  Error lineFailure(int rc, const std::string& what) {
    if (isVanished(rc)) vanished_ = true;
    return gpioError(id_, rc, what + " (line " + std::to_string(line_) + " of \"" + chip_ + "\")",
                     where_ + ".params.line");
  }
  Error inputFailure(int rc, const Input& in, const std::string& what) {
    if (isVanished(rc)) vanished_ = true;
    return gpioError(id_, rc,
                     what + " on \"" + in.name + "\" (line " + std::to_string(in.line) + " of \"" +
                         in.chip + "\")",
                     in.field + ".line");
  }

  std::string id_;
  std::shared_ptr<GpioLines> lines_;
  std::string chip_;
  unsigned line_;
  TimeNs width_;
  bool active_low_;
  std::vector<Input> inputs_;
  std::string where_;

  std::map<std::string, int> chips_;
  int out_handle_ = -1;
  bool opened_ = false;
  bool vanished_ = false;
  EventClock event_clock_;

  std::uint64_t pulses_ = 0, edges_seen_ = 0, edges_missing_ = 0, edges_late_ = 0, edges_extra_ = 0;
  TimeNs last_width_ns_ = 0, max_overrun_ns_ = 0;
};

}  // namespace

Result<std::unique_ptr<TriggerBackend>> makeGpioTrigger(const DeviceConfig& c,
                                                        std::shared_ptr<GpioLines> lines) {
  if (Status st = checkKnownParams(c, {"chip", "line", "pulse_width_us", "active_low", "exposure_inputs"}); !st)
    return std::move(st).error();
  Params p(c);
  auto chip = p.string("chip", std::nullopt);
  if (!chip) return std::move(chip).error();
  auto line = p.integer("line", std::nullopt, 0, 65535);
  if (!line) return std::move(line).error();
  auto width_us = p.number("pulse_width_us", 100.0, 1.0, 1e6);
  if (!width_us) return std::move(width_us).error();
  auto active_low = p.boolean("active_low", false);
  if (!active_low) return std::move(active_low).error();

  std::vector<Input> inputs;
  std::set<std::pair<std::string, long long>> used{{chip.value(), line.value()}};
  std::set<std::string> names;
  if (p.has("exposure_inputs")) {
    const auto& arr = c.params.at("exposure_inputs");
    if (!arr.is_array())
      return paramError(p.field("exposure_inputs"), "bad_type",
                        c.where + ": params.exposure_inputs must be a list of {name, line}");
    for (std::size_t i = 0; i < arr.size(); ++i) {
      const std::string f = p.field("exposure_inputs[" + std::to_string(i) + "]");
      const auto& e = arr[i];
      if (!e.is_object() || !e.contains("name") || !e.at("name").is_string() ||
          e.at("name").get<std::string>().empty())
        return paramError(
            f + ".name", "bad_type",
            c.where + ": exposure_inputs[" + std::to_string(i) + "] needs a non-empty \"name\"");
      if (!e.contains("line") || !e.at("line").is_number_integer() ||
          e.at("line").get<long long>() < 0 || e.at("line").get<long long>() > 65535)
        return paramError(f + ".line", "bad_type",
                          c.where + ": exposure_inputs[" + std::to_string(i) +
                              "].line must be an integer 0..65535");
      Input in;
      in.name = e.at("name").get<std::string>();
      in.line = e.at("line").get<unsigned>();
      in.chip = chip.value();
      if (e.contains("chip")) {
        if (!e.at("chip").is_string() || e.at("chip").get<std::string>().empty())
          return paramError(f + ".chip", "bad_type",
                            c.where + ": exposure_inputs[" + std::to_string(i) +
                                "].chip must be a non-empty string");
        in.chip = e.at("chip").get<std::string>();
      }
      if (e.contains("active_low")) {
        if (!e.at("active_low").is_boolean())
          return paramError(f + ".active_low", "bad_type",
                            c.where + ": active_low must be true or false");
        in.active_low = e.at("active_low").get<bool>();
      }
      in.field = f;
      if (!names.insert(in.name).second)
        return paramError(f + ".name", "duplicate",
                          c.where + ": exposure input \"" + in.name + "\" is listed twice");
      if (!used.insert({in.chip, in.line}).second)
        return paramError(f + ".line", "duplicate",
                          c.where + ": line " + std::to_string(in.line) + " of \"" + in.chip +
                              "\" is already used by this trigger");
      inputs.push_back(std::move(in));
    }
  }
  std::unique_ptr<TriggerBackend> b = std::make_unique<GpioTrigger>(
      c.id, std::move(lines), chip.value(), static_cast<unsigned>(line.value()),
      static_cast<TimeNs>(width_us.value() * 1e3), active_low.value(), std::move(inputs), c.where);
  return b;
}

}  // namespace polarig::drivers::gpio
