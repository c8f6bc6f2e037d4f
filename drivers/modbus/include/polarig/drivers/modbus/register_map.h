// The Modbus register map of a polarig light/polarizer/strobe controller:
// which holding register means what. The default map is documented in
// docs/backends/modbus.md; a rig config overrides single entries with
// params.registers. The simulated controller (sim/modbus) serves the same map.
// Thread-safety: reentrant (plain values).
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"

namespace polarig::drivers::modbus {

// Every named register (or block start). All are holding registers
// (function codes 3, 6, 16), addressed as on the wire (0-based).
enum class Reg : std::size_t {
  Status,               // R   status bits (kStatus*)
  Fault,                // R/W fault bits (kFault*); writing 0 clears
  MapVersion,           // R   kMapVersion
  LedCount,             // R   LEDs per pattern
  TableCapacity,        // R   table entries the controller can hold
  Strobe,               // W   1: emit one trigger pulse now
  PulseCount,           // R   pulses since power-up, mod 65536
  PolarizerTarget,      // R/W 0 cross, 1 parallel
  PolarizerInPosition,  // R   1 once the polarizer is at its target
  PatternSelect,        // R/W arm table entry N: shown now, latched by the next pulse
  LivePattern,          // R   entry that was live at the most recent pulse (0xFFFF: none)
  TableEntries,         // R/W valid entries in the table
  PatternApply,         // W   1: show the direct block now (leaves sequenced mode)
  AdvanceDelay,         // R/W after a pulse, advance to the next entry this late (units of 100 us)
  DirectBase,           // R/W block of led_count intensities for direct mode
  TableBase,            // R/W table: entry e, LED i at table_base + e * led_count + i
  kCount
};
constexpr std::size_t kRegCount = static_cast<std::size_t>(Reg::kCount);

constexpr std::uint16_t kMapVersion = 1;
constexpr std::uint16_t kNoEntry = 0xFFFF;

// Status word bits.
constexpr std::uint16_t kStatusReady = 1u << 0;         // controller up and configured
constexpr std::uint16_t kStatusFault = 1u << 1;         // fault word is not zero
constexpr std::uint16_t kStatusSequencing = 1u << 2;    // a table entry is armed
constexpr std::uint16_t kStatusInPosition = 1u << 3;    // polarizer at its target
constexpr std::uint16_t kStatusLightSettled = 1u << 4;  // last pattern change has settled

// Fault word bits.
constexpr std::uint16_t kFaultLedDriver = 1u << 0;
constexpr std::uint16_t kFaultOverTemperature = 1u << 1;
constexpr std::uint16_t kFaultPolarizerJam = 1u << 2;
constexpr std::uint16_t kFaultTableInvalid = 1u << 3;
constexpr std::uint16_t kFaultPulseOverrun = 1u << 4;  // pulse while the previous advance was pending

// "polarizer_jam, over_temperature" for the set bits of a fault word.
std::string describeFaultWord(std::uint16_t word);

// Intensity in [0, 1] <-> register value 0..65535.
std::uint16_t intensityToRegister(float v);
float registerToIntensity(std::uint16_t r);

class RegisterMap {
 public:
  static RegisterMap defaults();
  // Applies params.registers: {"name": address or null (absent)}. Errors name
  // `field` + ".<name>".
  static Result<RegisterMap> fromJson(const nlohmann::json& overrides, const std::string& field);

  static const char* name(Reg r);
  bool has(Reg r) const { return addr_[static_cast<std::size_t>(r)].has_value(); }
  std::uint16_t at(Reg r) const { return *addr_[static_cast<std::size_t>(r)]; }
  void set(Reg r, std::optional<std::uint16_t> a) { addr_[static_cast<std::size_t>(r)] = a; }
  // Hardware sequencing needs the table, its entry count, select and live read-back.
  bool canSequence() const {
    return has(Reg::TableBase) && has(Reg::TableEntries) && has(Reg::PatternSelect) &&
           has(Reg::LivePattern) && has(Reg::LedCount);
  }
  nlohmann::json toJson() const;

 private:
  std::array<std::optional<std::uint16_t>, kRegCount> addr_{};
};

// "register 40010 (pattern_select, address 9)": the 4xxxx convention (6 digits
// above 9998) and the wire address, so both readers of manuals are served.
std::string describeRegister(std::uint16_t address, const std::string& name);

}  // namespace polarig::drivers::modbus
