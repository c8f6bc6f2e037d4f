# Simulated Modbus light/polarizer/strobe controller (TCP and RTU) on the sim World.
if(NOT MODBUS_FOUND OR NOT TARGET polarig_backend_modbus)
  message(STATUS "polarig: libmodbus not found: simulated Modbus controller (sim/modbus) not built")
  return()
endif()
add_library(polarig_sim_modbus STATIC src/server.cpp)
target_include_directories(polarig_sim_modbus PUBLIC include)
# The register map is shared with the back end (drivers/modbus); the pymodbus
# peer in tests/unit/modbus has its own copy, so a wrong map still shows.
target_link_libraries(polarig_sim_modbus PUBLIC polarig_sim polarig_backend_modbus PkgConfig::MODBUS
  PRIVATE spdlog::spdlog polarig_warnings)
