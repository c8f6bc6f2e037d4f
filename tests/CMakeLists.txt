# Tests mirror the tree: tests/unit/<module>/, tests/sim/ (daemon plus simulated
# rig over the real socket). Each folder registers its own CTest tests.
include(GoogleTest)

# polarig_add_test(NAME SOURCES... LIBS ...): one GoogleTest executable,
# each TEST registered with CTest separately.
function(polarig_add_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS;LABELS" ${ARGN})
  if(NOT ARG_LABELS)
    set(ARG_LABELS unit)
  endif()
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} GTest::gtest GTest::gtest_main GTest::gmock polarig_warnings)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES LABELS "${ARG_LABELS}" TIMEOUT 240)
endfunction()

set(test_modules common drivers sim sequencer storage reconstruction geometry protocol net config daemon cli
  aravis v4l2 modbus gpio ftdi)
if(POLARIG_RECONSTRUCTION_ONLY)
  set(test_modules reconstruction geometry cli)
endif()
foreach(module IN LISTS test_modules)
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/unit/${module}/CMakeLists.txt)
    add_subdirectory(unit/${module})
  endif()
endforeach()
if(POLARIG_RECONSTRUCTION_ONLY)
  return()
endif()
add_subdirectory(package)
add_subdirectory(service)
add_subdirectory(slurm)
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/sim/CMakeLists.txt)
  add_subdirectory(sim)
endif()
add_subdirectory(python)   # the Python client (python/), against a real polarigd
add_subdirectory(browser)  # the console (console/) in chromium, against a real polarigd
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/conformance/CMakeLists.txt)
  add_subdirectory(conformance)
endif()
add_subdirectory(fuzz)
