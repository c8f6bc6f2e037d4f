# The installed tree and the Debian packages (label package): a small project
# built against `cmake --install` (find_package and pkg-config), and the .debs
# unpacked into a scratch root whose polarigd captures a sim take that its
# polarig reconstructs.
add_test(NAME package_consumer
  COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/consumer_test.sh ${CMAKE_BINARY_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/consumer)
set_tests_properties(package_consumer PROPERTIES LABELS package TIMEOUT 300 SKIP_RETURN_CODE 77)
add_test(NAME package_deb COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/deb_test.sh ${CMAKE_BINARY_DIR})
# RUN_SERIAL: it runs a polarigd on the sim rig, like tests/sim.
set_tests_properties(package_deb PROPERTIES LABELS package TIMEOUT 300 SKIP_RETURN_CODE 77 RUN_SERIAL TRUE)
