#include "polarig/drivers/modbus/register_map.h"

#include <cmath>

namespace polarig::drivers::modbus {
namespace {

constexpr std::array<const char*, kRegCount> kNames = {
    "status",        "fault",        "map_version",   "led_count",
    "table_capacity", "strobe",      "pulse_count",   "polarizer_target",
    "polarizer_in_position", "pattern_select", "live_pattern", "table_entries",
    "pattern_apply", "advance_delay", "direct_base",  "table_base"};
constexpr std::array<std::uint16_t, kRegCount> kDefaults = {0, 1, 2, 3, 4, 5, 6, 7,
                                                            8, 9, 10, 11, 12, 13, 256, 4096};

}  // namespace

std::string describeFaultWord(std::uint16_t word) {
  static const std::array<const char*, 5> kBits = {"led_driver", "over_temperature", "polarizer_jam",
                                                   "table_invalid", "pulse_overrun"};
  std::string out;
  for (std::size_t i = 0; i < 16; ++i) {
    if (!(word & (1u << i))) continue;
    if (!out.empty()) out += ", ";
    out += i < kBits.size() ? std::string(kBits[i]) : "bit" + std::to_string(i);
  }
  return out.empty() ? "none" : out;
}

std::uint16_t intensityToRegister(float v) {
  if (!(v > 0.0f)) return 0;  // also NaN
  if (v >= 1.0f) return 0xFFFF;
  return static_cast<std::uint16_t>(std::lround(static_cast<double>(v) * 65535.0));
}

float registerToIntensity(std::uint16_t r) { return static_cast<float>(r / 65535.0); }

RegisterMap RegisterMap::defaults() {
  RegisterMap m;
  for (std::size_t i = 0; i < kRegCount; ++i) m.addr_[i] = kDefaults[i];
  return m;
}

const char* RegisterMap::name(Reg r) { return kNames[static_cast<std::size_t>(r)]; }

Result<RegisterMap> RegisterMap::fromJson(const nlohmann::json& overrides, const std::string& field) {
  RegisterMap m = defaults();
  if (overrides.is_null()) return m;
  if (!overrides.is_object())
    return paramError(field, "bad_type", field + " must be an object of register name -> address");
  for (const auto& [key, value] : overrides.items()) {
    std::size_t idx = kRegCount;
    for (std::size_t i = 0; i < kRegCount; ++i)
      if (key == kNames[i]) idx = i;
    const std::string f = field + "." + key;
    if (idx == kRegCount) return paramError(f, "unknown_register", f + ": no such register in the map");
    if (value.is_null()) {
      m.addr_[idx].reset();
      continue;
    }
    if (!value.is_number_integer() || value.get<long long>() < 0 || value.get<long long>() > 65535)
      return paramError(f, "bad_value", f + " must be an address 0..65535 or null");
    m.addr_[idx] = static_cast<std::uint16_t>(value.get<int>());
  }
  for (Reg r : {Reg::Status}) {
    if (!m.has(r))
      return paramError(field + "." + name(r), "required",
                        field + "." + name(r) + " cannot be removed (open and recover verify it)");
  }
  return m;
}

nlohmann::json RegisterMap::toJson() const {
  nlohmann::json j = nlohmann::json::object();
  for (std::size_t i = 0; i < kRegCount; ++i)
    j[kNames[i]] = addr_[i] ? nlohmann::json(*addr_[i]) : nlohmann::json(nullptr);
  return j;
}

std::string describeRegister(std::uint16_t address, const std::string& name) {
  const long number = address <= 9998 ? 40001L + address : 400001L + address;
  return "register " + std::to_string(number) + " (" + name + ", address " + std::to_string(address) + ")";
}

}  // namespace polarig::drivers::modbus
