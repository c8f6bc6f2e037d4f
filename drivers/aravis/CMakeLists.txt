# Aravis back ends (GigE Vision / USB3 Vision). Built only when pkg-config
# found aravis-0.8 (top-level CMakeLists.txt reports it either way).
if(NOT ARAVIS_FOUND)
  message(STATUS "polarig: aravis-0.8 not found: the aravis camera back end is not built")
  return()
endif()

add_library(polarig_backend_aravis STATIC
  src/params.cpp
  src/camera.cpp
  src/action.cpp
  src/gvcp_probe.cpp
  src/backends.cpp)
target_include_directories(polarig_backend_aravis PUBLIC include)
# Imported targets' include directories are SYSTEM for consumers, so Aravis
# and GLib headers do not trip -Werror.
target_link_libraries(polarig_backend_aravis
  PUBLIC polarig_drivers
  PRIVATE PkgConfig::ARAVIS spdlog::spdlog polarig_warnings)
