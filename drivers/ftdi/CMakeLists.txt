# FTDI FT232H-class trigger in asynchronous bit-bang mode over libusb-1.0:
# trigger "ftdi". Without libusb this folder builds nothing.
if(NOT LIBUSB_FOUND)
  message(STATUS "polarig: ftdi back end not built (libusb-1.0 not found)")
  return()
endif()
add_library(polarig_backend_ftdi STATIC
  src/backends.cpp
  src/bitbang.cpp
  src/ftdi_trigger.cpp
  src/libusb_bus.cpp)
target_include_directories(polarig_backend_ftdi PUBLIC include PRIVATE src)
target_link_libraries(polarig_backend_ftdi PUBLIC polarig_drivers
  PRIVATE PkgConfig::LIBUSB polarig_warnings)
message(STATUS "polarig: ftdi back end (trigger ftdi) built against libusb ${LIBUSB_VERSION}")
