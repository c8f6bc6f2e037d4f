# The device kit: role interfaces, the framework-owned wrappers, the registry.
# Hardware back ends live in drivers/<name>/ (below).
add_library(polarig_drivers STATIC
  src/buffer_pool.cpp
  src/device.cpp
  src/link_supervisor.cpp
  src/roles.cpp
  src/registry.cpp)
target_include_directories(polarig_drivers PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>)
target_link_libraries(polarig_drivers PUBLIC polarig_common nlohmann_json::nlohmann_json spdlog::spdlog
  PRIVATE polarig_warnings)

# Hardware back ends, one library each (polarig_backend_<name>), each with a
# register<Name>Backends(BackendRegistry&) entry point the daemon calls.
# POLARIG_HARDWARE_BACKENDS (default: all) leaves some out, e.g. for a build
# on a machine that will never drive that hardware.
set(POLARIG_HARDWARE_BACKENDS "aravis;v4l2;modbus;gpio;ftdi" CACHE STRING
  "hardware back ends to build (each also needs its library)")
foreach(backend IN LISTS POLARIG_HARDWARE_BACKENDS)
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${backend}/CMakeLists.txt)
    add_subdirectory(${backend})
  endif()
endforeach()
