# Tests of the aravis back end (drivers/aravis) and of the simulated GigE
# Vision camera (sim/gige). The networked ones run each test process in its
# own network namespace (private_loopback.h: the host's lo carries only
# 127.0.0.1, and Aravis binds a fake camera only to an interface address), so
# they need no RESOURCE_LOCK; without the privilege they skip, saying why.
if(NOT TARGET polarig_backend_aravis OR NOT TARGET polarig_sim_gige)
  return()
endif()

function(polarig_aravis_test name)
  cmake_parse_arguments(ARG "NETWORK" "LOCK" "SOURCES;LIBS" ${ARGN})
  if(ARG_NETWORK)
    add_executable(${name} ${ARG_SOURCES} private_loopback.cpp private_loopback_main.cpp)
    target_link_libraries(${name} PRIVATE ${ARG_LIBS} GTest::gtest polarig_warnings)
  else()
    add_executable(${name} ${ARG_SOURCES})
    target_link_libraries(${name} PRIVATE ${ARG_LIBS} GTest::gtest GTest::gtest_main polarig_warnings)
  endif()
  target_include_directories(${name} SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
  set(props LABELS aravis TIMEOUT 60)
  if(ARG_LOCK)
    list(APPEND props RESOURCE_LOCK ${ARG_LOCK})
  endif()
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES ${props})
endfunction()

polarig_aravis_test(polarig_aravis_params_tests
  SOURCES params_test.cpp
  LIBS polarig_backend_aravis
  LOCK aravis_127.0.0.31)

polarig_aravis_test(polarig_aravis_gige_tests
  SOURCES gige_camera_test.cpp
  LIBS polarig_backend_aravis polarig_sim_gige polarig_sim opencv_core
  NETWORK)

# The outside peer: Aravis's standalone fake camera as a child process. Its
# own main (exit 77 = skipped: tool or network namespace missing), so it is
# one CTest test, not one per TEST.
add_executable(polarig_aravis_outside_peer_tests outside_peer_test.cpp private_loopback.cpp)
target_link_libraries(polarig_aravis_outside_peer_tests PRIVATE polarig_backend_aravis polarig_sim_gige polarig_sim
  GTest::gtest polarig_warnings)
target_include_directories(polarig_aravis_outside_peer_tests SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
add_test(NAME AravisOutsidePeer COMMAND polarig_aravis_outside_peer_tests)
# RUN_SERIAL: a separate process streaming over loopback is timing-sensitive.
set_tests_properties(AravisOutsidePeer PROPERTIES LABELS aravis SKIP_RETURN_CODE 77 TIMEOUT 60 RUN_SERIAL TRUE)

# A whole take through the real driver (stereo pair on 127.0.0.2 / .3)
# against the sim-only path.
polarig_aravis_test(polarig_aravis_take_tests
  SOURCES whole_take_test.cpp
  LIBS polarig_backend_aravis polarig_sim_gige polarig_sim polarig_sequencer polarig_storage polarig_config
    polarig_reconstruction opencv_core opencv_imgcodecs Eigen3::Eigen
  NETWORK)

# A real camera, when one is attached and named (exit 77 = skipped, saying why).
add_executable(polarig_aravis_real_camera_tests real_camera_test.cpp)
target_link_libraries(polarig_aravis_real_camera_tests PRIVATE polarig_backend_aravis polarig_sim_gige polarig_sim
  PkgConfig::ARAVIS GTest::gtest polarig_warnings)
target_include_directories(polarig_aravis_real_camera_tests SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
add_test(NAME AravisRealCamera COMMAND polarig_aravis_real_camera_tests)
set_tests_properties(AravisRealCamera PROPERTIES LABELS "aravis;hil" SKIP_RETURN_CODE 77 TIMEOUT 60)

# A camera that goes away: two arv-fake-gv-camera-0.8 processes as the
# cameras of a real polarigd, killed mid-take and idle and started again
# (exit 77 = skipped: tool or network namespace missing). Label hil: it runs
# outside processes on the network like a stage does.
add_executable(polarig_aravis_camera_loss_tests camera_loss_test.cpp private_loopback.cpp)
target_link_libraries(polarig_aravis_camera_loss_tests PRIVATE polarig_backend_aravis polarig_client
  nlohmann_json::nlohmann_json GTest::gtest polarig_warnings)
target_include_directories(polarig_aravis_camera_loss_tests PRIVATE ${PROJECT_SOURCE_DIR}/tests/sim
  ${PROJECT_SOURCE_DIR}/drivers/aravis/src)
target_compile_definitions(polarig_aravis_camera_loss_tests PRIVATE POLARIGD_BINARY="$<TARGET_FILE:polarigd>")
add_dependencies(polarig_aravis_camera_loss_tests polarigd)
add_test(NAME AravisCameraLoss COMMAND polarig_aravis_camera_loss_tests)
set_tests_properties(AravisCameraLoss PROPERTIES LABELS "aravis;hil" SKIP_RETURN_CODE 77 TIMEOUT 180 RUN_SERIAL TRUE)
