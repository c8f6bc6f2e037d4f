// The Modbus light, polarizer and strobe back ends: each turns its role's
// hooks into register reads and writes on a (possibly shared) Link.
#include "polarig/drivers/modbus/backends.h"

#include <cstdio>

#include <spdlog/spdlog.h>

#include "polarig/drivers/modbus/link.h"
#include "polarig/drivers/modbus/register_map.h"

namespace polarig::drivers {
namespace mb = modbus;
namespace {

std::string hex16(std::uint16_t v) {
  char buf[8];
  std::snprintf(buf, sizeof buf, "0x%04x", v);
  return buf;
}

// What the three roles share: params, link, counters, the status check and
// the re-apply on a replaced link. Thread-bound: the Device wrapper serialises.
class Core {
 public:
  Core(const DeviceConfig& c, mb::ModbusParams p, std::shared_ptr<mb::Link> link)
      : id_(c.id), params_(std::move(p)), link_(std::move(link)) {
    who_.device = id_;
    who_.policy = params_.policy;
    who_.stats = &stats_;
  }
  virtual ~Core() = default;

  const mb::RegisterMap& map() const { return params_.map; }
  std::string reg(mb::Reg r) const { return mb::RegisterMap::name(r); }

  Status read1(mb::Reg r, std::uint16_t& out) { return link_->readRegisters(who_, map().at(r), 1, reg(r), &out); }
  Status write1(mb::Reg r, std::uint16_t v, std::int64_t* sent = nullptr) {
    return link_->writeRegister(who_, map().at(r), v, reg(r), sent);
  }

  Status openCore() {
    Status st = link_->ensureConnected(who_);
    if (!st) return st;
    st = verifyStatus();
    if (!st) return st;
    st = configure(true, false);
    if (!st) return st;
    applied_generation_ = link_->generation();
    return {};
  }

  // Reconnects a lost link, checks the controller and re-applies this
  // device's config (for the light: the table or the last pattern).
  Status recoverCore() {
    if (link_->lost()) {
      Status st = link_->connect(who_);
      if (!st) return st;
    }
    Status st = verifyStatus();
    if (!st) return st;
    st = configure(false, link_->generation() != applied_generation_);
    if (!st) return st;
    applied_generation_ = link_->generation();
    return {};
  }

  // Before each command: a link replaced by another device's recover() has
  // this device's config re-applied first.
  Status sync() {
    if (link_->lost())
      return deviceError(id_, "disconnected", id_ + ": link to " + link_->params().describe() +
                                                  " is down (recover() reconnects)");
    if (link_->generation() == applied_generation_) return {};
    Status st = configure(false, true);
    if (!st) return st;
    applied_generation_ = link_->generation();
    return {};
  }

  Status verifyStatus() {
    std::uint16_t status = 0;
    Status st = read1(mb::Reg::Status, status);
    if (!st) return st;
    const std::string where = id_ + ": unit " + std::to_string(params_.policy.unit) + " " +
                              mb::describeRegister(map().at(mb::Reg::Status), "status");
    if (map().has(mb::Reg::MapVersion)) {
      std::uint16_t version = 0;
      st = read1(mb::Reg::MapVersion, version);
      if (!st) return st;
      if (version != mb::kMapVersion)
        return deviceError(id_, "bad_config",
                           id_ + ": controller register map version " + std::to_string(version) +
                               ", this back end speaks " + std::to_string(mb::kMapVersion));
    }
    if (status & mb::kStatusFault) {
      std::uint16_t fault = 0;
      if (map().has(mb::Reg::Fault)) {
        st = read1(mb::Reg::Fault, fault);
        if (!st) return st;
      }
      return deviceError(id_, "controller_fault",
                         where + ": controller reports a fault (status " + hex16(status) + ", fault word " +
                             hex16(fault) + ": " + mb::describeFaultWord(fault) + ")");
    }
    if (!(status & mb::kStatusReady))
      return deviceError(id_, "not_ready", where + ": controller not ready (status " + hex16(status) + ")");
    return {};
  }

  nlohmann::json baseInfo(const char* role) const {
    return {{"model", std::string("modbus ") + role + " controller"},
            {"endpoint", link_->params().describe()},
            {"unit", params_.policy.unit},
            {"response_timeout_ms", params_.policy.response_timeout_ms},
            {"retries", params_.policy.retries},
            {"registers", map().toJson()}};
  }
  bool lost() const { return link_->lost(); }

 protected:
  // Role set-up: `first` at open(); otherwise a re-apply, after a new
  // connection (`link_replaced`) or a recover() on the same one.
  virtual Status configure(bool first, bool link_replaced) = 0;

  std::string id_;
  mb::ModbusParams params_;
  std::shared_ptr<mb::Link> link_;
  mb::LinkStats stats_;
  mb::Requester who_;
  std::uint64_t applied_generation_ = 0;
};

// Light controller. Direct mode: the intensities go to the direct block, then
// pattern_apply commits them at once (so no half-written pattern is shown).
// Sequenced mode: a table, pattern_select arms an entry, each pulse advances.
class ModbusLight final : public LightBackend, private Core {
 public:
  ModbusLight(const DeviceConfig& c, mb::ModbusParams p, std::shared_ptr<mb::Link> link)
      : Core(c, std::move(p), std::move(link)) {}

  Status open() override { return openCore(); }
  void close() override {}
  Status recover() override { return recoverCore(); }
  bool disconnected() const override { return lost(); }
  nlohmann::json info() const override {
    nlohmann::json j = baseInfo("light");
    j["led_count"] = led_count_;
    j["table_capacity"] = table_capacity_;
    j["can_sequence"] = canSequence();
    return j;
  }
  nlohmann::json counters() const override {
    nlohmann::json j = stats_.toJson();
    j["patterns_written"] = patterns_written_;
    j["tables_uploaded"] = tables_uploaded_;
    j["reapplied"] = reapplied_;
    return j;
  }

  Status setPattern(const Pattern&, const std::vector<float>& intensities) override {
    Status st = sync();
    if (!st) return st;
    std::vector<std::uint16_t> values(intensities.size());
    for (std::size_t i = 0; i < values.size(); ++i) values[i] = mb::intensityToRegister(intensities[i]);
    st = checkLedCount(values.size());
    if (!st) return st;
    st = writeDirect(values);
    if (!st) return st;
    last_direct_ = std::move(values);
    table_live_ = false;
    ++patterns_written_;
    return {};
  }

  // The map must have the table registers, and a controller that reports
  // its capacity must report room for one (0 means it holds no table).
  bool canSequence() const override { return map().canSequence() && !(capacity_known_ && table_capacity_ == 0); }

  Status uploadTable(const std::vector<std::vector<float>>& table) override {
    if (!canSequence()) return LightBackend::uploadTable(table);
    if (table.empty()) return paramError("table", "empty", id_ + ": a pattern table needs at least one entry");
    if (table_capacity_ > 0 && table.size() > table_capacity_)
      return paramError("table", "too_long",
                        id_ + ": the controller holds " + std::to_string(table_capacity_) +
                            " table entries, the take needs " + std::to_string(table.size()));
    Status st = sync();
    if (!st) return st;
    std::vector<std::vector<std::uint16_t>> values(table.size());
    for (std::size_t e = 0; e < table.size(); ++e) {
      st = checkLedCount(table[e].size());
      if (!st) return st;
      values[e].resize(table[e].size());
      for (std::size_t i = 0; i < table[e].size(); ++i) values[e][i] = mb::intensityToRegister(table[e][i]);
    }
    st = writeTable(values);
    if (!st) return st;
    table_ = std::move(values);
    table_live_ = true;
    armed_ = 0;
    ++tables_uploaded_;
    return {};
  }

  Status selectEntry(std::size_t entry) override {
    if (!canSequence()) return LightBackend::selectEntry(entry);
    // A sequencing mistake of the caller, not a device fault.
    if (!table_live_) return paramError("entry", "no_table", id_ + ": select_entry without an uploaded table");
    if (entry >= table_.size())
      return paramError("entry", "out_of_range",
                        id_ + ": table entry " + std::to_string(entry) + " of " + std::to_string(table_.size()));
    Status st = sync();
    if (!st) return st;
    st = write1(mb::Reg::PatternSelect, static_cast<std::uint16_t>(entry));
    if (!st) return st;
    armed_ = entry;
    return {};
  }

  Result<std::size_t> liveEntry() override {
    if (!canSequence()) return LightBackend::liveEntry();
    Status st = sync();
    if (!st) return std::move(st).error();
    std::uint16_t live = 0;
    st = read1(mb::Reg::LivePattern, live);
    if (!st) return std::move(st).error();
    const std::string where = id_ + ": unit " + std::to_string(params_.policy.unit) + " " +
                              mb::describeRegister(map().at(mb::Reg::LivePattern), reg(mb::Reg::LivePattern));
    if (live == mb::kNoEntry) return deviceError(id_, "no_pulse", where + ": no pulse since the table was armed");
    if (table_live_ && live >= table_.size())
      return deviceError(id_, "bad_readback",
                         where + ": live entry " + std::to_string(live) + " outside the table of " +
                             std::to_string(table_.size()));
    return static_cast<std::size_t>(live);
  }

 private:
  Status configure(bool first, bool link_replaced) override {
    if (map().has(mb::Reg::LedCount)) {
      std::uint16_t n = 0;
      Status st = read1(mb::Reg::LedCount, n);
      if (!st) return st;
      led_count_ = n;
    }
    if (map().has(mb::Reg::TableCapacity)) {
      std::uint16_t n = 0;
      Status st = read1(mb::Reg::TableCapacity, n);
      if (!st) return st;
      table_capacity_ = n;
      capacity_known_ = true;
    }
    if (params_.advance_delay_ms >= 0 && map().has(mb::Reg::AdvanceDelay)) {
      Status st = write1(mb::Reg::AdvanceDelay, static_cast<std::uint16_t>(params_.advance_delay_ms * 10));
      if (!st) return st;
    }
    if (first) return {};
    // Re-apply what the controller showed before the link went (it may have
    // been power-cycled): the table and the armed entry, or the last pattern.
    // A table the controller still holds (its entry count agrees) is kept:
    // a re-upload can take seconds on RS-485.
    if (table_live_) {
      // The controller says whether it still holds the table (a reconnect
      // after a timeout usually finds it intact; a power cycle does not).
      std::uint16_t entries = 0;
      Status st = read1(mb::Reg::TableEntries, entries);
      if (!st) return st;
      if (entries == table_.size()) return {};
      ++reapplied_;
      st = writeTable(table_);
      if (!st) return st;
      return write1(mb::Reg::PatternSelect, static_cast<std::uint16_t>(armed_));
    }
    if (!link_replaced || last_direct_.empty()) return {};
    ++reapplied_;
    return writeDirect(last_direct_);
  }

  Status checkLedCount(std::size_t n) const {
    if (led_count_ > 0 && n != led_count_)
      return deviceError(id_, "bad_config",
                         id_ + ": the controller drives " + std::to_string(led_count_) + " LEDs (" +
                             mb::describeRegister(map().at(mb::Reg::LedCount), "led_count") + "), the rig has " +
                             std::to_string(n));
    return {};
  }

  Status writeDirect(const std::vector<std::uint16_t>& values) {
    Status st = link_->writeRegisters(who_, map().at(mb::Reg::DirectBase), values, reg(mb::Reg::DirectBase));
    if (!st) return st;
    return write1(mb::Reg::PatternApply, 1);
  }

  Status writeTable(const std::vector<std::vector<std::uint16_t>>& values) {
    const std::size_t stride = values.empty() ? 0 : values[0].size();
    const std::size_t base = map().at(mb::Reg::TableBase);
    if (base + stride * values.size() > 65536)
      return deviceError(id_, "bad_config",
                         id_ + ": a table of " + std::to_string(values.size()) + " x " + std::to_string(stride) +
                             " registers from " + mb::describeRegister(static_cast<std::uint16_t>(base), "table_base") +
                             " runs past address 65535");
    for (std::size_t e = 0; e < values.size(); ++e) {
      Status st = link_->writeRegisters(who_, static_cast<std::uint16_t>(base + e * stride), values[e],
                                        "table_base entry " + std::to_string(e));
      if (!st) return st;
    }
    Status st = write1(mb::Reg::TableEntries, static_cast<std::uint16_t>(values.size()));
    if (!st) return st;
    return write1(mb::Reg::PatternSelect, 0);
  }

  std::size_t led_count_ = 0;
  std::size_t table_capacity_ = 0;
  bool capacity_known_ = false;
  std::vector<std::uint16_t> last_direct_;
  std::vector<std::vector<std::uint16_t>> table_;
  bool table_live_ = false;
  std::size_t armed_ = 0;
  std::uint64_t patterns_written_ = 0, tables_uploaded_ = 0, reapplied_ = 0;
};

class ModbusPolarizer final : public PolarizerBackend, private Core {
 public:
  ModbusPolarizer(const DeviceConfig& c, mb::ModbusParams p, std::shared_ptr<mb::Link> link)
      : Core(c, std::move(p), std::move(link)) {}
  Status open() override { return openCore(); }
  void close() override {}
  Status recover() override { return recoverCore(); }
  bool disconnected() const override { return lost(); }
  nlohmann::json info() const override { return baseInfo("polarizer"); }
  nlohmann::json counters() const override {
    nlohmann::json j = stats_.toJson();
    j["moves"] = moves_;
    return j;
  }

  Status moveTo(Polarization target) override {
    Status st = sync();
    if (!st) return st;
    st = write1(mb::Reg::PolarizerTarget, target == Polarization::Parallel ? 1 : 0);
    if (!st) return st;
    commanded_ = target;
    has_commanded_ = true;
    ++moves_;
    return {};
  }

  Result<PolarizerReading> read() override {
    Status st = sync();
    if (!st) return std::move(st).error();
    const std::uint16_t t_addr = map().at(mb::Reg::PolarizerTarget);
    const std::uint16_t p_addr = map().at(mb::Reg::PolarizerInPosition);
    std::uint16_t target = 0, in_pos = 0;
    if (p_addr == t_addr + 1) {  // the default map: one request for both
      std::uint16_t both[2] = {0, 0};
      st = link_->readRegisters(who_, t_addr, 2, reg(mb::Reg::PolarizerTarget), both);
      target = both[0];
      in_pos = both[1];
    } else {
      st = read1(mb::Reg::PolarizerTarget, target);
      if (st) st = read1(mb::Reg::PolarizerInPosition, in_pos);
    }
    if (!st) return std::move(st).error();
    if (target > 1)
      return deviceError(id_, "bad_readback",
                         id_ + ": unit " + std::to_string(params_.policy.unit) + " " +
                             mb::describeRegister(t_addr, reg(mb::Reg::PolarizerTarget)) + " reads " +
                             std::to_string(target) + " (0 cross, 1 parallel expected)");
    return PolarizerReading{target == 1 ? Polarization::Parallel : Polarization::Cross, in_pos != 0};
  }

 private:
  Status configure(bool first, bool) override {
    // After a reconnect or a fault the controller may have restarted at its
    // default: command the state the host believes in again.
    if (!first && has_commanded_) return write1(mb::Reg::PolarizerTarget, commanded_ == Polarization::Parallel);
    return {};
  }
  Polarization commanded_ = Polarization::Cross;
  bool has_commanded_ = false;
  std::uint64_t moves_ = 0;
};

class ModbusTrigger final : public TriggerBackend, private Core {
 public:
  ModbusTrigger(const DeviceConfig& c, mb::ModbusParams p, std::shared_ptr<mb::Link> link)
      : Core(c, std::move(p), std::move(link)) {}
  Status open() override { return openCore(); }
  void close() override {}
  Status recover() override { return recoverCore(); }
  bool disconnected() const override { return lost(); }
  nlohmann::json info() const override { return baseInfo("strobe"); }
  nlohmann::json counters() const override {
    nlohmann::json j = stats_.toJson();
    j["pulses"] = pulses_;
    return j;
  }

  Result<TimeNs> fire() override {
    Status st = sync();
    if (!st) return std::move(st).error();
    std::int64_t sent = 0;
    st = write1(mb::Reg::Strobe, 1, &sent);
    if (!st) return std::move(st).error();
    ++pulses_;
    return TimeNs{sent};
  }

 private:
  Status configure(bool, bool) override { return {}; }
  std::uint64_t pulses_ = 0;
};

// Parses, checks that the map has what the role needs, and shares the link.
template <typename Impl, typename Base>
Result<std::unique_ptr<Base>> make(const DeviceConfig& c, int default_retries, std::initializer_list<mb::Reg> needs) {
  auto p = mb::parseParams(c, default_retries);
  if (!p) return std::move(p).error();
  for (mb::Reg r : needs)
    if (!p->map.has(r)) {
      const std::string f = c.where + ".params.registers." + mb::RegisterMap::name(r);
      return paramError(f, "required", f + " is needed by a modbus " + toString(c.kind));
    }
  auto link = mb::Link::acquire(p->link, c.where + ".params." + (p->link.transport == "tcp" ? "port" : "device"));
  if (!link) return std::move(link).error();
  return std::unique_ptr<Base>(std::make_unique<Impl>(c, std::move(p).value(), std::move(link).value()));
}

}  // namespace

void registerModbusBackends(BackendRegistry& registry) {
  registry.addLight("modbus", [](const DeviceConfig& c) {
    return make<ModbusLight, LightBackend>(c, 2, {mb::Reg::DirectBase, mb::Reg::PatternApply});
  });
  registry.addPolarizer("modbus", [](const DeviceConfig& c) {
    return make<ModbusPolarizer, PolarizerBackend>(c, 2, {mb::Reg::PolarizerTarget, mb::Reg::PolarizerInPosition});
  });
  // No retries by default: a strobe whose answer was lost may still have
  // pulsed, and a second pulse would expose the cameras twice.
  registry.addTrigger("modbus", [](const DeviceConfig& c) {
    return make<ModbusTrigger, TriggerBackend>(c, 0, {mb::Reg::Strobe});
  });
}

}  // namespace polarig::drivers
