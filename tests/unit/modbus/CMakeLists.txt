# Modbus back ends against our simulated controller (TCP, RTU on a socat pty
# pair) and against outside peers (pymodbus server, mbpoll master).
if(NOT TARGET polarig_backend_modbus OR NOT TARGET polarig_sim_modbus)
  message(STATUS "polarig: Modbus tests not built (libmodbus missing)")
  return()
endif()

# One GoogleTest executable per file; a test that skips (missing socat,
# pymodbus, mbpoll) exits 77 (main.cpp), which CTest reports as skipped.
# LABEL: one label (gtest_discover_tests in CMake 3.25 splits a list).
function(polarig_modbus_test name label)
  add_executable(${name} ${ARGN} main.cpp)
  target_link_libraries(${name} PRIVATE polarig_backend_modbus polarig_sim_modbus polarig_sim polarig_drivers
    PkgConfig::MODBUS GTest::gtest GTest::gmock polarig_warnings)
  target_compile_definitions(${name} PRIVATE
    POLARIG_MODBUS_TEST_DIR="${CMAKE_CURRENT_SOURCE_DIR}")
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60
    PROPERTIES TIMEOUT 60 SKIP_RETURN_CODE 77 LABELS ${label})
endfunction()

polarig_modbus_test(polarig_modbus_tcp_tests unit test_backend_tcp.cpp)
polarig_modbus_test(polarig_modbus_rtu_tests unit test_rtu.cpp)
# Outside peers (pymodbus, mbpoll): wire-level, label hil as in STYLE.md.
polarig_modbus_test(polarig_modbus_peer_tests hil test_outside_peers.cpp)
