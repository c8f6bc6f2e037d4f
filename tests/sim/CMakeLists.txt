# The daemon plus the simulated rig, over the real socket. Each test starts
# its own polarigd; RUN_SERIAL keeps them from fighting over two cores (timing).
foreach(t capture faults bad_input calibration)
  add_executable(sim_${t}_test ${t}_test.cpp)
  target_link_libraries(sim_${t}_test PRIVATE polarig_client nlohmann_json::nlohmann_json
    opencv_core opencv_imgcodecs GTest::gtest GTest::gtest_main polarig_warnings)
  target_include_directories(sim_${t}_test PRIVATE ${OpenCV_INCLUDE_DIRS})
  target_compile_definitions(sim_${t}_test PRIVATE POLARIGD_BINARY="$<TARGET_FILE:polarigd>"
    POLARIG_SIM_RIG_CONFIG="${PROJECT_SOURCE_DIR}/config/rig.sim.json")
  add_dependencies(sim_${t}_test polarigd)
  gtest_discover_tests(sim_${t}_test DISCOVERY_TIMEOUT 60
    PROPERTIES LABELS "sim" TIMEOUT 300 RUN_SERIAL TRUE)
endforeach()
