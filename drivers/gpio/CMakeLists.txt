# GPIO back ends through libgpiod 1.6 (the v1 C API): trigger "gpio" and
# polarizer "gpio-lc". Without libgpiod this folder builds nothing.
if(NOT GPIOD_FOUND)
  message(STATUS "polarig: gpio back ends not built (libgpiod not found)")
  return()
endif()
add_library(polarig_backend_gpio STATIC
  src/backends.cpp
  src/gpio_common.cpp
  src/gpio_lc_polarizer.cpp
  src/gpio_trigger.cpp
  src/libgpiod_lines.cpp)
target_include_directories(polarig_backend_gpio PUBLIC include PRIVATE src)
target_link_libraries(polarig_backend_gpio PUBLIC polarig_drivers
  PRIVATE PkgConfig::GPIOD polarig_warnings)
message(STATUS "polarig: gpio back ends (trigger gpio, polarizer gpio-lc) built against libgpiod ${GPIOD_VERSION}")
