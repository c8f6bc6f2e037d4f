// GPIO back ends over libgpiod 1.6: trigger "gpio" (one output line pulsed per
// shot, optional exposure-active inputs read back as timestamped edges) and
// polarizer "gpio-lc" (a liquid-crystal rotator switched by a logic level).
// Parameters and timing: docs/backends/gpio.md.
// Thread-safety: thread-bound (the device wrappers serialise calls).
#pragma once

#include <memory>
#include <nlohmann/json.hpp>

#include "polarig/drivers/gpio/gpio_lines.h"
#include "polarig/drivers/registry.h"

namespace polarig::drivers {

// Registers trigger "gpio" and polarizer "gpio-lc", both on the real libgpiod.
void registerGpioBackends(BackendRegistry& registry);

// Every GPIO chip with its lines, for `polarig devices probe`:
// [{"name","label","path","num_lines","lines":[{"offset","name","consumer",
//   "used","direction","active_low"}]}]. Empty where there are no chips.
nlohmann::json probeGpio();

namespace gpio {

// The factories behind the registry entries, with the seam injected (tests
// pass a mock). They check params and return InvalidParams errors naming the
// field; nothing is opened until open().
Result<std::unique_ptr<TriggerBackend>> makeGpioTrigger(const DeviceConfig& c,
                                                        std::shared_ptr<GpioLines> lines);
Result<std::unique_ptr<PolarizerBackend>> makeGpioLcPolarizer(const DeviceConfig& c,
                                                              std::shared_ptr<GpioLines> lines);
nlohmann::json probeGpio(GpioLines& lines);

}  // namespace gpio
}  // namespace polarig::drivers
