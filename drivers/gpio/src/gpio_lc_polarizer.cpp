// Polarizer "gpio-lc": a liquid-crystal polarization rotator whose driver box
// takes a logic level (one line, optionally a complementary second line for a
// differential input, optionally a drive-enable line). An LC cell has no
// position sensor: "in position" means switch_ms has passed since the level
// last changed, nothing more.
#include <cerrno>

#include "gpio_common.h"
#include "polarig/drivers/gpio/backends.h"

namespace polarig::drivers::gpio {
namespace {

constexpr const char* kConsumer = "polarig";

struct OutLine {
  std::string role;  // "line", "complement_line", "enable_line"
  unsigned offset = 0;
  int handle = -1;
};

class GpioLcPolarizer final : public PolarizerBackend {
 public:
  GpioLcPolarizer(std::string id, std::shared_ptr<GpioLines> lines, std::string chip, unsigned line,
                  std::optional<unsigned> complement, std::optional<unsigned> enable,
                  int cross_level, bool active_low, TimeNs switch_ns, std::string where)
      : id_(std::move(id)),
        lines_(std::move(lines)),
        chip_(std::move(chip)),
        cross_level_(cross_level),
        active_low_(active_low),
        switch_ns_(switch_ns),
        where_(std::move(where)) {
    main_.role = "line";
    main_.offset = line;
    if (complement) complement_ = OutLine{"complement_line", *complement, -1};
    if (enable) enable_ = OutLine{"enable_line", *enable, -1};
  }
  ~GpioLcPolarizer() override { release(); }

  Status open() override {
    release();
    Status st = requestAll();
    if (!st) {
      release();
      return st;
    }
    vanished_ = false;
    return {};
  }

  void close() override {
    // Drive disabled before the lines are let go, so the cell is not left
    // driven by a line nobody owns.
    if (enable_ && enable_->handle >= 0) (void)lines_->setValue(enable_->handle, 0);
    release();
  }

  Status recover() override { return open(); }

  bool disconnected() const override {
    return vanished_ || (chip_handle_ >= 0 && !lines_->chipPresent(chip_));
  }

  Status moveTo(Polarization target) override {
    if (chip_handle_ < 0)
      return deviceError(id_, "not_open", id_ + ": gpio-lc polarizer is not open");
    const int level = levelFor(target);
    if (level == level_) {
      target_ = target;
      return {};  // already there (or switching there): the settle clock keeps running
    }
    level_ = -1;  // unknown until both lines are driven: a failed move is re-driven next time
    if (Status st = set(main_, level); !st) return st;
    if (complement_) {
      if (Status st = set(*complement_, 1 - level); !st) return st;
    }
    level_ = level;
    target_ = target;
    last_change_ns_ = SteadyClock::instance().now();
    switches_++;
    return {};
  }

  Result<PolarizerReading> read() override {
    if (chip_handle_ < 0)
      return deviceError(id_, "not_open", id_ + ": gpio-lc polarizer is not open");
    if (!lines_->chipPresent(chip_)) {
      vanished_ = true;
      Error e =
          deviceError(id_, "disconnected",
                      id_ + ": GPIO chip \"" + chip_ + "\" is gone [" + where_ + ".params.chip]");
      e.field = where_ + ".params.chip";
      return e;
    }
    PolarizerReading r;
    r.target = target_;
    r.in_position = SteadyClock::instance().now() - last_change_ns_ >= switch_ns_;
    return r;
  }

  nlohmann::json info() const override {
    nlohmann::json j = {
        {"driver", "libgpiod"},      {"chip", chip_},
        {"line", main_.offset},      {"cross_level", cross_level_},
        {"active_low", active_low_}, {"switch_ms", static_cast<double>(switch_ns_) / 1e6},
        {"position_sensor", false}};
    if (complement_) j["complement_line"] = complement_->offset;
    if (enable_) j["enable_line"] = enable_->offset;
    return j;
  }

  nlohmann::json counters() const override { return {{"switches", switches_}}; }

 private:
  int levelFor(Polarization p) const {
    return p == Polarization::Cross ? cross_level_ : 1 - cross_level_;
  }

  Status request(OutLine& l, int initial, int n) {
    const std::string field = where_ + ".params." + l.role;
    if (l.offset >= static_cast<unsigned>(n)) {
      Error e = deviceError(id_, "no_such_line",
                            id_ + ": " + l.role + " " + std::to_string(l.offset) +
                                " does not exist on \"" + chip_ + "\" (it has " +
                                std::to_string(n) + " lines) [" + field + "]");
      e.field = field;
      return e;
    }
    const int h = lines_->requestOutput(chip_handle_, l.offset, active_low_, initial, kConsumer);
    if (h < 0)
      return gpioError(
          id_, h,
          "cannot request " + l.role + " " + std::to_string(l.offset) + " of \"" + chip_ + "\"",
          field);
    l.handle = h;
    return {};
  }

  Status requestAll() {
    const int ch = lines_->openChip(chip_);
    if (ch < 0)
      return gpioError(id_, ch == -ENODEV ? -ENOENT : ch, "cannot open GPIO chip \"" + chip_ + "\"",
                       where_ + ".params.chip");
    chip_handle_ = ch;
    const int n = lines_->numLines(ch);
    if (n < 0)
      return gpioError(id_, n, "cannot read the line count of \"" + chip_ + "\"",
                       where_ + ".params.chip");
    // Start at cross: the state Polarizer::commanded() assumes at open. The
    // cell's real state before this is unknown, so the settle clock starts now.
    const int level = levelFor(Polarization::Cross);
    if (Status st = request(main_, level, n); !st) return st;
    if (complement_) {
      if (Status st = request(*complement_, 1 - level, n); !st) return st;
    }
    if (enable_) {
      if (Status st = request(*enable_, 1, n); !st) return st;
    }
    level_ = level;
    target_ = Polarization::Cross;
    last_change_ns_ = SteadyClock::instance().now();
    return {};
  }

  Status set(OutLine& l, int value) {
    const int rc = lines_->setValue(l.handle, value);
    if (rc == 0) return {};
    if (isVanished(rc)) vanished_ = true;
    return gpioError(
        id_, rc, "cannot set " + l.role + " " + std::to_string(l.offset) + " of \"" + chip_ + "\"",
        where_ + ".params." + l.role);
  }

  void release() {
    main_.handle = -1;
    if (complement_) complement_->handle = -1;
    if (enable_) enable_->handle = -1;
    if (chip_handle_ >= 0) lines_->closeChip(chip_handle_);
    chip_handle_ = -1;
    level_ = -1;
  }

  std::string id_;
  std::shared_ptr<GpioLines> lines_;
  std::string chip_;
  OutLine main_;
  std::optional<OutLine> complement_;
  std::optional<OutLine> enable_;
  int cross_level_;
  bool active_low_;
  TimeNs switch_ns_;
  std::string where_;

  int chip_handle_ = -1;
  int level_ = -1;
  Polarization target_ = Polarization::Cross;
  TimeNs last_change_ns_ = 0;
  bool vanished_ = false;
  std::uint64_t switches_ = 0;
};

}  // namespace

Result<std::unique_ptr<PolarizerBackend>> makeGpioLcPolarizer(const DeviceConfig& c,
                                                              std::shared_ptr<GpioLines> lines) {
  if (Status st = checkKnownParams(c, {"chip", "line", "cross_level", "switch_ms", "active_low", "complement_line",
                                       "enable_line"});
      !st)
    return std::move(st).error();
  Params p(c);
  auto chip = p.string("chip", std::nullopt);
  if (!chip) return std::move(chip).error();
  auto line = p.integer("line", std::nullopt, 0, 65535);
  if (!line) return std::move(line).error();
  auto cross = p.integer("cross_level", 0, 0, 1);
  if (!cross) return std::move(cross).error();
  // No default: a guessed switch time would make "in position" a guess too.
  auto switch_ms = p.number("switch_ms", std::nullopt, 0.0, 10'000.0);
  if (!switch_ms) return std::move(switch_ms).error();
  auto active_low = p.boolean("active_low", false);
  if (!active_low) return std::move(active_low).error();
  std::optional<unsigned> complement, enable;
  if (p.has("complement_line")) {
    auto v = p.integer("complement_line", std::nullopt, 0, 65535);
    if (!v) return std::move(v).error();
    complement = static_cast<unsigned>(v.value());
  }
  if (p.has("enable_line")) {
    auto v = p.integer("enable_line", std::nullopt, 0, 65535);
    if (!v) return std::move(v).error();
    enable = static_cast<unsigned>(v.value());
  }
  const auto main_line = static_cast<unsigned>(line.value());
  if ((complement && *complement == main_line) || (enable && *enable == main_line) ||
      (complement && enable && *complement == *enable))
    return paramError(
        p.field(complement && *complement == main_line ? "complement_line" : "enable_line"),
        "duplicate", c.where + ": line, complement_line and enable_line must be different lines");
  std::unique_ptr<PolarizerBackend> b = std::make_unique<GpioLcPolarizer>(
      c.id, std::move(lines), chip.value(), main_line, complement, enable,
      static_cast<int>(cross.value()), active_low.value(), msToNs(switch_ms.value()), c.where);
  return b;
}

}  // namespace polarig::drivers::gpio
