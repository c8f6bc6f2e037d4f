// V4L2 (UVC USB) camera back end "v4l2", and the "v4l2_software" trigger
// back end that publishes pulse times to the software-capture pulse bus.
// See docs/backends/v4l2.md for params and the software-capture rule.
#pragma once

#include <memory>
#include <nlohmann/json.hpp>

#include "polarig/drivers/registry.h"
#include "polarig/drivers/v4l2/io.h"
#include "polarig/drivers/v4l2/pulse_bus.h"

namespace polarig::drivers {
namespace v4l2 {

struct V4l2Options {
  std::shared_ptr<V4l2Io> io;  // null: the real kernel (systemV4l2Io())
  PulseBus* pulses = nullptr;  // null: defaultPulseBus()
};

}  // namespace v4l2

// Registers camera "v4l2" and trigger "v4l2_software" over the real kernel.
void registerV4l2Backends(BackendRegistry& registry);
// The same over another seam or bus (tests: a mocked UVC camera).
void registerV4l2Backends(BackendRegistry& registry, v4l2::V4l2Options options);

// Every /dev/video* with driver, card, bus, capabilities and formats (sizes
// where the driver enumerates discrete ones), for `polarig devices probe`.
// A node that cannot be opened or queried is listed with an "error".
nlohmann::json probeV4l2();
nlohmann::json probeV4l2(v4l2::V4l2Io& io);

}  // namespace polarig::drivers
