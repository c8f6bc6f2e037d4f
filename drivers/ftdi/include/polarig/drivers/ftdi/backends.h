// FTDI FT232H-class trigger "ftdi": one pin (D0..D7 of an interface) driven in
// asynchronous bit-bang mode; one pulse is one bulk write whose bytes the chip
// clocks out at the bit-bang rate. Parameters and timing: docs/backends/ftdi.md.
// Thread-safety: thread-bound (the device wrapper serialises calls).
#pragma once

#include <memory>
#include <nlohmann/json.hpp>

#include "polarig/drivers/ftdi/usb_bus.h"
#include "polarig/drivers/registry.h"

namespace polarig::drivers {

// Registers trigger "ftdi" on the real libusb.
void registerFtdiBackends(BackendRegistry& registry);

// FTDI-class USB devices (vendor 0x0403), for `polarig devices probe`:
// [{"vid":"0x0403","pid":"0x6014","serial","product","bus","address","port_path"}].
// Empty where there are none (or no USB bus).
nlohmann::json probeFtdi();

namespace ftdi {

// FTDI vendor requests (bmRequestType 0x40) and modes used here.
constexpr std::uint8_t kSioReset = 0x00;
constexpr std::uint8_t kSioSetBaudrate = 0x03;
constexpr std::uint8_t kSioSetBitmode = 0x0B;
constexpr std::uint16_t kResetSio = 0;
constexpr std::uint8_t kBitmodeReset = 0x00;
constexpr std::uint8_t kBitmodeBitbang = 0x01;

// How a pulse width becomes bytes at a bit-bang clock (H-class chips:
// baud = 12 MHz / divisor with the 120 MHz clock divided by 10; the chip
// clocks out one byte per 1 / (rate_factor * baud)).
struct BitbangPlan {
  unsigned divisor = 0;       // 2..16383, integer (no fractional part)
  std::uint16_t value = 0;    // SIO_SET_BAUDRATE wValue
  std::uint16_t index = 0;    // SIO_SET_BAUDRATE wIndex (high byte: clock bits, low: interface)
  double byte_period_ns = 0;  // one bit-bang byte on the pins
  unsigned high_bytes = 0;    // bytes at the active level; one idle byte follows
  double width_ns = 0;        // high_bytes * byte_period_ns: the width on the pin
};
constexpr unsigned kMaxHighBytes = 511;  // + 1 idle byte = one 512-byte high-speed packet
Result<BitbangPlan> planBitbang(double width_ns, unsigned ftdi_index, double rate_factor,
                                double max_byte_rate_hz, const std::string& field);

// The factory behind the registry entry, with the bus injected (tests pass a
// mock). Checks params (InvalidParams naming the field); opens nothing.
Result<std::unique_ptr<TriggerBackend>> makeFtdiTrigger(const DeviceConfig& c,
                                                        std::shared_ptr<UsbBus> bus);
nlohmann::json probeFtdi(UsbBus& bus);

}  // namespace ftdi
}  // namespace polarig::drivers
