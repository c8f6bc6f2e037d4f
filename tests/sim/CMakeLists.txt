# The daemon plus the simulated rig, over the real socket. Each test starts
# its own polarigd; RUN_SERIAL keeps them from fighting over two cores (timing).
foreach(t capture faults bad_input lifecycle crash calibration geometry_accuracy)
  add_executable(sim_${t}_test ${t}_test.cpp)
  target_link_libraries(sim_${t}_test PRIVATE polarig_client nlohmann_json::nlohmann_json
    opencv_core opencv_imgcodecs opencv_imgproc opencv_calib3d GTest::gtest GTest::gtest_main polarig_warnings)
  target_include_directories(sim_${t}_test PRIVATE ${OpenCV_INCLUDE_DIRS})
  target_compile_definitions(sim_${t}_test PRIVATE POLARIGD_BINARY="$<TARGET_FILE:polarigd>"
    POLARIG_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
    POLARIG_SIM_RIG_CONFIG="${PROJECT_SOURCE_DIR}/config/rig.sim.json"
    POLARIG_CLI_BINARY="$<TARGET_FILE:polarig>")
  add_dependencies(sim_${t}_test polarigd polarig)
  set(labels sim)
  if(t STREQUAL "crash")
    set(labels "sim;crash")  # a minute of kill -9 and restart
  elseif(t STREQUAL "geometry_accuracy")
    set(labels "sim;accuracy")  # the face's ray cast at camera open: seconds
  endif()
  gtest_discover_tests(sim_${t}_test DISCOVERY_TIMEOUT 60
    PROPERTIES LABELS "${labels}" TIMEOUT 300 RUN_SERIAL TRUE)
endforeach()

# Storage fault injection: an LD_PRELOAD shim polarigd runs under
# (storage_fault_shim.c: ENOSPC on writes, EIO on flushes, a nearly full
# statvfs, armed by a control file the test writes).
add_library(storage_fault_shim SHARED storage_fault_shim.c)
target_link_libraries(storage_fault_shim PRIVATE ${CMAKE_DL_LIBS})
add_executable(sim_storage_faults_test storage_faults_test.cpp)
target_link_libraries(sim_storage_faults_test PRIVATE polarig_client nlohmann_json::nlohmann_json
  GTest::gtest GTest::gtest_main polarig_warnings)
target_compile_definitions(sim_storage_faults_test PRIVATE POLARIGD_BINARY="$<TARGET_FILE:polarigd>"
  STORAGE_FAULT_SHIM="$<TARGET_FILE:storage_fault_shim>")
add_dependencies(sim_storage_faults_test polarigd storage_fault_shim)
gtest_discover_tests(sim_storage_faults_test DISCOVERY_TIMEOUT 60
  PROPERTIES LABELS "sim" TIMEOUT 300 RUN_SERIAL TRUE)

# The network listeners (TCP, HTTP/WebSocket) with tokens and roles, and the
# polarig CLI over them.
add_executable(sim_network_test network_test.cpp)
target_link_libraries(sim_network_test PRIVATE polarig_client nlohmann_json::nlohmann_json
  GTest::gtest GTest::gtest_main polarig_warnings)
target_compile_definitions(sim_network_test PRIVATE POLARIGD_BINARY="$<TARGET_FILE:polarigd>"
  POLARIG_CLI_BINARY="$<TARGET_FILE:polarig>"
  POLARIG_SIM_RIG_CONFIG="${PROJECT_SOURCE_DIR}/config/rig.sim.json")
add_dependencies(sim_network_test polarigd polarig)
gtest_discover_tests(sim_network_test DISCOVERY_TIMEOUT 60 PROPERTIES LABELS sim TIMEOUT 300 RUN_SERIAL TRUE)
