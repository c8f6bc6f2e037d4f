# Camera conformance suite: the checks in camera_conformance.cpp, run over
# every camera back end (one <name>_conformance.cpp instantiation each).
set(_conformance_sources camera_conformance.cpp sim_conformance.cpp v4l2_conformance.cpp)
set(_conformance_libs polarig_sim polarig_v4l2_mock polarig_backend_v4l2 polarig_drivers polarig_common)
# The Aravis back end joins when it is built and its instantiation exists
# (a simulated GigE Vision camera from sim/gige).
if(TARGET polarig_backend_aravis AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/aravis_conformance.cpp)
  list(APPEND _conformance_sources aravis_conformance.cpp)
  list(APPEND _conformance_libs polarig_backend_aravis polarig_sim_gige)
  message(STATUS "polarig: camera conformance includes aravis")
endif()
add_executable(polarig_camera_conformance ${_conformance_sources})
target_include_directories(polarig_camera_conformance PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(polarig_camera_conformance PRIVATE ${_conformance_libs}
  GTest::gtest GTest::gtest_main GTest::gmock polarig_warnings)
# Serialised: a fake GigE camera binds UDP 3956 on its address, one at a time.
# RUN_SERIAL too: the aravis instance streams real GVSP over loopback, and a
# test busy on the other core can starve its receive thread until packets
# drop (a frame then arrives Corrupt, seen once in a full ctest -j2 run).
gtest_discover_tests(polarig_camera_conformance DISCOVERY_TIMEOUT 60
  PROPERTIES LABELS "conformance" TIMEOUT 240 RESOURCE_LOCK camera_conformance RUN_SERIAL TRUE)
