// Shared by the GPIO back ends: params checks, errno -> Error, precise holds,
// kernel event timestamps -> CLOCK_MONOTONIC. Thread-safety: reentrant.
#pragma once

#include <optional>
#include <string>

#include "polarig/drivers/gpio/gpio_lines.h"
#include "polarig/drivers/registry.h"

namespace polarig::drivers::gpio {

// Reads params fields; errors are InvalidParams naming `<where>.params.<key>`.
class Params {
 public:
  explicit Params(const DeviceConfig& c) : c_(c) {}
  Result<std::string> string(const std::string& key,
                             const std::optional<std::string>& fallback) const;
  Result<long long> integer(const std::string& key, const std::optional<long long>& fallback,
                            long long min, long long max) const;
  Result<double> number(const std::string& key, const std::optional<double>& fallback, double min,
                        double max) const;
  Result<bool> boolean(const std::string& key, bool fallback) const;
  bool has(const std::string& key) const;
  std::string field(const std::string& key) const { return c_.where + ".params." + key; }

 private:
  const DeviceConfig& c_;
};

// Names a failed libgpiod call: device, chip, line and the config field.
// ENODEV/ENXIO become reason "disconnected" (the chip went away).
Error gpioError(const std::string& device, int neg_errno, const std::string& what,
                const std::string& field);
bool isVanished(int neg_errno);

// Sleeps to 1 ms before `deadline` (CLOCK_MONOTONIC, absolute) and spins
// the rest: the scheduler's wake-up slack is tens of microseconds to
// milliseconds, a spin is exact to the clock read.
void holdUntil(TimeNs deadline);

// The v1 uAPI stamps events with CLOCK_REALTIME before Linux 5.7 and with
// CLOCK_MONOTONIC since. The two differ by decades on any running system, so
// the nearer of the two "now"s tells which one a timestamp is on; a realtime
// one is moved onto the monotonic clock with the current offset.
struct EventClock {
  enum class Kind { Unknown, Monotonic, Realtime };
  Kind kind = Kind::Unknown;
  TimeNs toMonotonic(TimeNs kernel_ts, TimeNs mono_now, TimeNs real_now);
  std::string name() const;
};

}  // namespace polarig::drivers::gpio
