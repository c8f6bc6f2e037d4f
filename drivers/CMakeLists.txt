# The device kit: role interfaces, the framework-owned wrappers, the registry.
# Hardware back ends (drivers/aravis, drivers/modbus, ...) come with issue 4.
add_library(polarig_drivers STATIC
  src/buffer_pool.cpp
  src/device.cpp
  src/roles.cpp
  src/registry.cpp)
target_include_directories(polarig_drivers PUBLIC include)
target_link_libraries(polarig_drivers PUBLIC polarig_common nlohmann_json::nlohmann_json spdlog::spdlog
  PRIVATE polarig_warnings)
