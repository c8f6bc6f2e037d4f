cmake_minimum_required(VERSION 3.25)
project(polarig VERSION 0.1.0 LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE RelWithDebInfo)
endif()

option(POLARIG_WERROR "Treat warnings as errors" ON)
option(POLARIG_BUILD_TESTS "Build the tests" ON)
option(POLARIG_BUILD_BENCH "Build the benchmarks" ON)
# libFuzzer targets (tests/fuzz/, preset "fuzz"); needs clang. Without it the
# fuzz corpora are still replayed as CTest cases.
option(POLARIG_FUZZ "Build the libFuzzer targets (clang only)" OFF)
if(POLARIG_FUZZ AND NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
  message(FATAL_ERROR "POLARIG_FUZZ needs clang (libFuzzer); configure with the \"fuzz\" preset "
                      "or -DCMAKE_CXX_COMPILER=clang++ (this is ${CMAKE_CXX_COMPILER_ID})")
endif()
# A build for a reconstruction node (a cluster node, a workstation): the
# reconstruction core and `polarig` only, without the daemon, the drivers, the
# simulator or their libraries (docs/deploy.md).
option(POLARIG_RECONSTRUCTION_ONLY "Build only the reconstruction core and the polarig command" OFF)
include(GNUInstallDirs)
# `install`/CPack's preinstall do not rebuild everything first: install what
# was built (the package test runs after the build, on a loaded machine).
set(CMAKE_SKIP_INSTALL_ALL_DEPENDENCY TRUE)

# Strict warnings for our own targets only (not for third-party headers).
add_library(polarig_warnings INTERFACE)
# BUILD_INTERFACE: the installed package names this target (static libraries
# list their private links) but must not hand our warnings to its users.
set(polarig_warning_flags
  -Wall -Wextra -Wpedantic -Wshadow -Wnon-virtual-dtor -Wold-style-cast -Wcast-align
  -Woverloaded-virtual -Wimplicit-fallthrough -Wformat=2
  $<$<BOOL:${POLARIG_WERROR}>:-Werror>)
target_compile_options(polarig_warnings INTERFACE "$<BUILD_INTERFACE:${polarig_warning_flags}>")

find_package(Threads REQUIRED)
find_package(PkgConfig REQUIRED)
find_package(nlohmann_json 3 CONFIG REQUIRED)
find_package(OpenCV 4 REQUIRED COMPONENTS core imgcodecs imgproc calib3d aruco)
find_package(Eigen3 3.3 NO_MODULE REQUIRED)
find_package(OpenEXR 3 CONFIG REQUIRED)
find_package(CLI11 CONFIG REQUIRED)

# Boost.Asio and Boost.Beast (HTTP/1.1, WebSocket), header-only from Debian's
# libboost-dev: Beast needs Boost.Asio, so the whole project uses it (the
# polarig client too: tcp:// and ws://, also in a reconstruction-only build).
find_package(Boost 1.74 REQUIRED)
add_library(polarig_asio INTERFACE)
target_link_libraries(polarig_asio INTERFACE Boost::headers)
target_compile_definitions(polarig_asio INTERFACE BOOST_ASIO_NO_DEPRECATED)

if(POLARIG_RECONSTRUCTION_ONLY)
  message(STATUS "polarig: reconstruction core and polarig only (POLARIG_RECONSTRUCTION_ONLY)")
  add_subdirectory(common)
  add_subdirectory(reconstruction)
  add_subdirectory(cli)
  if(POLARIG_BUILD_TESTS)
    enable_testing()
    find_package(GTest CONFIG REQUIRED)
    add_subdirectory(tests)
  endif()
  add_subdirectory(packaging)
  return()
endif()

find_package(spdlog CONFIG REQUIRED)

# Hardware libraries: detected and reported here; their back ends come with
# the hardware issue. Missing ones are said plainly, not silently skipped.
pkg_check_modules(ARAVIS IMPORTED_TARGET aravis-0.8)
pkg_check_modules(MODBUS IMPORTED_TARGET libmodbus)
pkg_check_modules(GPIOD IMPORTED_TARGET libgpiod)
pkg_check_modules(LIBUSB IMPORTED_TARGET libusb-1.0)
pkg_check_modules(LIBV4L2 IMPORTED_TARGET libv4l2)
foreach(lib ARAVIS MODBUS GPIOD LIBUSB LIBV4L2)
  if(${lib}_FOUND)
    message(STATUS "polarig: ${lib} ${${lib}_VERSION} found")
  else()
    message(STATUS "polarig: ${lib} not found (scripts/install-deps.sh installs it)")
  endif()
endforeach()

# Module libraries; dependencies point one way:
#   common <- drivers <- sim, sequencer; common <- storage; common <- protocol;
#   config <- (drivers, sequencer); daemon <- everything; cli <- protocol.
add_subdirectory(common)
add_subdirectory(drivers)
add_subdirectory(sim)
add_subdirectory(sequencer)
add_subdirectory(storage)
add_subdirectory(reconstruction)
add_subdirectory(protocol)
add_subdirectory(config)
add_subdirectory(daemon)
add_subdirectory(cli)

if(POLARIG_BUILD_TESTS)
  enable_testing()
  find_package(GTest CONFIG REQUIRED)
  add_subdirectory(tests)
endif()
if(POLARIG_BUILD_BENCH)
  add_subdirectory(bench)
endif()
add_subdirectory(packaging)
