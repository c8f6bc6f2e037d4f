polarig_add_test(reconstruction_tests
  SOURCES analytic_test.cpp gaussian_test.cpp map_io_test.cpp take_test.cpp
  LIBS polarig_reconstruction opencv_core opencv_imgcodecs Eigen3::Eigen nlohmann_json::nlohmann_json)
target_compile_definitions(reconstruction_tests PRIVATE POLARIG_CLI_BINARY="$<TARGET_FILE:polarig>")
add_dependencies(reconstruction_tests polarig)

if(NOT TARGET polarigd)
  return()  # a POLARIG_RECONSTRUCTION_ONLY build
endif()
# The adaptive normal filter against the sim's head and sensor, in process
# (small crops, about 10 s in all; label accuracy).
polarig_add_test(reconstruction_filter_tests
  SOURCES adaptive_filter_test.cpp
  LIBS polarig_reconstruction polarig_sim opencv_core opencv_imgproc opencv_imgcodecs Eigen3::Eigen nlohmann_json::nlohmann_json
  LABELS accuracy)

# The same rule on the sim's skin head (issue 11: skin relief, subsurface
# blur, varying specular albedo and exponent, both sensor presets).
# One process for every case: the skin's ray cast (a few seconds per relief
# level) is shared by the cases of that level, which separate processes
# would each pay again.
add_executable(reconstruction_skin_tests skin_accuracy_test.cpp)
target_link_libraries(reconstruction_skin_tests PRIVATE polarig_reconstruction polarig_sim opencv_core opencv_imgproc
  opencv_imgcodecs Eigen3::Eigen nlohmann_json::nlohmann_json GTest::gtest GTest::gtest_main polarig_warnings)
add_test(NAME SkinAccuracy COMMAND reconstruction_skin_tests)
set_tests_properties(SkinAccuracy PROPERTIES LABELS "accuracy" TIMEOUT 300)

# End to end against the simulator through the real daemon (label sim,
# RUN_SERIAL like tests/sim: it starts its own polarigd).
add_executable(reconstruction_sim_tests sim_accuracy_test.cpp)
target_link_libraries(reconstruction_sim_tests PRIVATE polarig_reconstruction polarig_client opencv_core
  opencv_imgcodecs Eigen3::Eigen nlohmann_json::nlohmann_json GTest::gtest GTest::gtest_main polarig_warnings)
target_compile_definitions(reconstruction_sim_tests PRIVATE POLARIGD_BINARY="$<TARGET_FILE:polarigd>"
  POLARIG_MODBUS_STAGE_CONFIG="${PROJECT_SOURCE_DIR}/tests/sim/rig.modbus-stage.json"
  POLARIG_PROTOCOL_STAGE_CONFIG="${PROJECT_SOURCE_DIR}/tests/sim/rig.protocol-stage.json")
add_dependencies(reconstruction_sim_tests polarigd)
gtest_discover_tests(reconstruction_sim_tests DISCOVERY_TIMEOUT 60
  PROPERTIES LABELS "sim" TIMEOUT 300 RUN_SERIAL TRUE)
