# polarigd as a systemd service: the sd_notify protocol against a fake
# NOTIFY_SOCKET (READY=1 timing, STOPPING=1, WATCHDOG=1) and --check-config.
polarig_add_test(service_notify_tests
  SOURCES notify_unit_test.cpp
  LIBS polarig_daemon)
if(NOT LIBSYSTEMD_FOUND)
  target_compile_definitions(service_notify_tests PRIVATE POLARIG_NO_LIBSYSTEMD=1)
endif()

add_executable(service_daemon_test daemon_notify_test.cpp)
target_link_libraries(service_daemon_test PRIVATE polarig_client nlohmann_json::nlohmann_json
  GTest::gtest GTest::gtest_main polarig_warnings)
target_compile_definitions(service_daemon_test PRIVATE POLARIGD_BINARY="$<TARGET_FILE:polarigd>"
  POLARIG_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
if(NOT LIBSYSTEMD_FOUND)
  target_compile_definitions(service_daemon_test PRIVATE POLARIG_NO_LIBSYSTEMD=1)
endif()
add_dependencies(service_daemon_test polarigd)
gtest_discover_tests(service_daemon_test DISCOVERY_TIMEOUT 60
  PROPERTIES LABELS "sim" TIMEOUT 240 RUN_SERIAL TRUE)
