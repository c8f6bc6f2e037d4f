# The console in Debian's chromium, driven by playwright-core under node --test,
# against polarigd on the embedded simulated rig (tests/browser/run.sh). Skips
# (77) only when /usr/bin/chromium is absent. RUN_SERIAL: the browser, the
# daemon and its SCHED_IDLE reconstruction share two cores with nothing else.
add_test(NAME console_browser COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/run.sh)
set_tests_properties(console_browser PROPERTIES
  LABELS "browser"
  TIMEOUT 300
  RUN_SERIAL TRUE
  SKIP_RETURN_CODE 77
  ENVIRONMENT "POLARIGD=$<TARGET_FILE:polarigd>;SCREENSHOT_DIR=${CMAKE_CURRENT_BINARY_DIR}/screenshots")
