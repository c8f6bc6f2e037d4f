# Modbus TCP/RTU back ends (light, polarizer, strobe) over libmodbus.
if(NOT MODBUS_FOUND)
  message(STATUS "polarig: libmodbus not found: Modbus back ends (drivers/modbus) not built")
  return()
endif()
add_library(polarig_backend_modbus STATIC
  src/register_map.cpp
  src/link.cpp
  src/backends.cpp)
target_include_directories(polarig_backend_modbus PUBLIC include)
target_link_libraries(polarig_backend_modbus PUBLIC polarig_drivers PkgConfig::MODBUS
  PRIVATE spdlog::spdlog polarig_warnings)
