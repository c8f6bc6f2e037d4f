#include "gpio_common.h"

#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <ctime>

namespace polarig::drivers::gpio {

bool Params::has(const std::string& key) const {
  return c_.params.is_object() && c_.params.contains(key) && !c_.params.at(key).is_null();
}

Result<std::string> Params::string(const std::string& key,
                                   const std::optional<std::string>& fallback) const {
  if (!has(key)) {
    if (fallback) return *fallback;
    return paramError(field(key), "missing", c_.where + ": params." + key + " is required");
  }
  const auto& v = c_.params.at(key);
  if (!v.is_string() || v.get<std::string>().empty())
    return paramError(field(key), "bad_type",
                      c_.where + ": params." + key + " must be a non-empty string");
  return v.get<std::string>();
}

Result<long long> Params::integer(const std::string& key, const std::optional<long long>& fallback,
                                  long long min, long long max) const {
  if (!has(key)) {
    if (fallback) return *fallback;
    return paramError(field(key), "missing", c_.where + ": params." + key + " is required");
  }
  const auto& v = c_.params.at(key);
  if (!v.is_number_integer())
    return paramError(field(key), "bad_type", c_.where + ": params." + key + " must be an integer");
  const long long x = v.get<long long>();
  if (x < min || x > max)
    return paramError(field(key), "bad_value",
                      c_.where + ": params." + key + " must be " + std::to_string(min) + ".." +
                          std::to_string(max) + " (got " + std::to_string(x) + ")");
  return x;
}

Result<double> Params::number(const std::string& key, const std::optional<double>& fallback,
                              double min, double max) const {
  if (!has(key)) {
    if (fallback) return *fallback;
    return paramError(field(key), "missing", c_.where + ": params." + key + " is required");
  }
  const auto& v = c_.params.at(key);
  if (!v.is_number())
    return paramError(field(key), "bad_type", c_.where + ": params." + key + " must be a number");
  const double x = v.get<double>();
  if (!(x >= min && x <= max))
    return paramError(field(key), "bad_value",
                      c_.where + ": params." + key + " must be in " + std::to_string(min) + ".." +
                          std::to_string(max));
  return x;
}

Result<bool> Params::boolean(const std::string& key, bool fallback) const {
  if (!has(key)) return fallback;
  const auto& v = c_.params.at(key);
  if (!v.is_boolean())
    return paramError(field(key), "bad_type",
                      c_.where + ": params." + key + " must be true or false");
  return v.get<bool>();
}

bool isVanished(int neg_errno) { return neg_errno == -ENODEV || neg_errno == -ENXIO; }

Error gpioError(const std::string& device, int neg_errno, const std::string& what,
                const std::string& field) {
  const int err = -neg_errno;
  std::string reason = "gpio_error";
  std::string hint;
  switch (err) {
    case ENOENT:
      reason = "no_such_chip";
      hint = " (no such device node; `gpiodetect` lists the chips)";
      break;
    case EACCES:
    case EPERM:
      reason = "permission_denied";
      hint =
          " (the daemon's user needs access to the chip's device node, e.g. a udev rule or the "
          "gpio group)";
      break;
    case EBUSY:
      reason = "line_busy";
      hint = " (requested by another consumer; `gpioinfo` shows which)";
      break;
    case EINVAL:
      reason = "bad_line";
      break;
    case ENODEV:
    case ENXIO:
      reason = "disconnected";
      hint = " (the chip went away)";
      break;
    default:
      break;
  }
  Error e = deviceError(
      device, reason, device + ": " + what + ": " + std::strerror(err) + hint + " [" + field + "]");
  e.field = field;
  return e;
}

void holdUntil(TimeNs deadline) {
  // As the sequencer's waits: a wake-up up to 1 ms late still ends on time.
  constexpr TimeNs kSpin = 1 * kMillisecond;
  SteadyClock& clock = SteadyClock::instance();
  TimeNs now = clock.now();
  if (deadline - now > kSpin) {
    const TimeNs wake = deadline - kSpin;
    timespec ts{};
    ts.tv_sec = static_cast<time_t>(wake / kSecond);
    ts.tv_nsec = static_cast<long>(wake % kSecond);
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, nullptr) == EINTR) {
    }
  }
  while (clock.now() < deadline) {
  }
}

TimeNs EventClock::toMonotonic(TimeNs kernel_ts, TimeNs mono_now, TimeNs real_now) {
  const TimeNs to_mono = std::llabs(kernel_ts - mono_now);
  const TimeNs to_real = std::llabs(kernel_ts - real_now);
  kind = to_real < to_mono ? Kind::Realtime : Kind::Monotonic;
  return kind == Kind::Realtime ? kernel_ts - (real_now - mono_now) : kernel_ts;
}

std::string EventClock::name() const {
  switch (kind) {
    case Kind::Unknown:
      return "unknown";
    case Kind::Monotonic:
      return "monotonic";
    case Kind::Realtime:
      return "realtime";
  }
  return "unknown";
}

}  // namespace polarig::drivers::gpio
