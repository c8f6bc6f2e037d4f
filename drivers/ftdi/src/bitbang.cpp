// Pulse width -> bit-bang clock and byte count. The arithmetic, once:
//   baud        = 12 MHz / n              (H-class chip, 120 MHz / 10, integer n)
//   byte rate   = rate_factor * baud      (async bit-bang clocks bytes faster
//                                          than the UART baud; FTDI's AN232R-01
//                                          gives 16, measure it: ftdi.md)
//   byte period = n / (rate_factor * 12 MHz)
//   width       = high_bytes * byte period
// n is chosen for about 100 bytes per pulse (quantisation <= 0.5 %), never
// faster than max_byte_rate_hz, at most 16383 (the 14-bit divisor).
#include <algorithm>
#include <cmath>
#include <cstdio>

#include "polarig/drivers/ftdi/backends.h"

namespace polarig::drivers::ftdi {

namespace {
constexpr double kBaseClockHz = 12e6;
constexpr double kTargetBytes = 100;
constexpr unsigned kMaxDivisor = 16383;
constexpr double kTolerance = 0.05;

std::string us(double ns) {
  char b[32];
  std::snprintf(b, sizeof b, "%.3f us", ns / 1e3);
  return b;
}
}  // namespace

Result<BitbangPlan> planBitbang(double width_ns, unsigned ftdi_index, double rate_factor,
                                double max_byte_rate_hz, const std::string& field) {
  const double clk = rate_factor * kBaseClockHz;  // byte rate at divisor 1
  const auto n_min = std::max(2u, static_cast<unsigned>(std::ceil(clk / max_byte_rate_hz)));
  if (n_min > kMaxDivisor)
    return paramError(field, "bad_value", "max_byte_rate_hz is below the slowest bit-bang clock");
  const double ideal = width_ns * 1e-9 * clk / kTargetBytes;
  const auto n = static_cast<unsigned>(std::clamp(
      std::llround(ideal), static_cast<long long>(n_min), static_cast<long long>(kMaxDivisor)));
  BitbangPlan p;
  p.divisor = n;
  p.byte_period_ns = n / clk * 1e9;
  const long long bytes = std::max(1LL, std::llround(width_ns / p.byte_period_ns));
  if (bytes > kMaxHighBytes)
    return paramError(field, "bad_value",
                      "pulse_width_us " + us(width_ns) +
                          " is longer than one bit-bang write can hold (" +
                          us(kMaxHighBytes * kMaxDivisor / clk * 1e9) + " at most)");
  p.high_bytes = static_cast<unsigned>(bytes);
  p.width_ns = p.high_bytes * p.byte_period_ns;
  if (std::fabs(p.width_ns - width_ns) > kTolerance * width_ns)
    return paramError(field, "bad_value",
                      "pulse_width_us " + us(width_ns) +
                          " cannot be made within 5 % at a bit-bang rate of at most " +
                          std::to_string(static_cast<long long>(max_byte_rate_hz)) +
                          " bytes/s (nearest: " + us(p.width_ns) +
                          "); raise max_byte_rate_hz or choose a multiple of " +
                          us(p.byte_period_ns));
  // SIO_SET_BAUDRATE on H-class chips: wValue = divisor bits 0..15 (integer n,
  // no fraction bits); wIndex high byte carries divisor bits 16.. and bit 17
  // of the encoding (0x0200 after the shift) selects the 120 MHz / 10 clock;
  // the low byte is the interface (A = 1).
  p.value = static_cast<std::uint16_t>(n);
  p.index = static_cast<std::uint16_t>(0x0200u | ftdi_index);
  return p;
}

}  // namespace polarig::drivers::ftdi
