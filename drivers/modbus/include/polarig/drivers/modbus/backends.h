// Modbus TCP/RTU back ends (libmodbus): light "modbus", polarizer "modbus",
// trigger "modbus" (strobe register). The register map and every params field
// are in docs/backends/modbus.md.
#pragma once

#include "polarig/drivers/registry.h"

namespace polarig::drivers {

void registerModbusBackends(BackendRegistry& registry);

}  // namespace polarig::drivers
