# Unit tests of the V4L2 back end over the mocked UVC camera (no device
# needed), plus one test on a real camera that skips (77) without one.
if(NOT TARGET polarig_backend_v4l2)
  return()
endif()
polarig_add_test(polarig_v4l2_tests
  SOURCES test_negotiation.cpp test_streaming.cpp test_probe.cpp
  LIBS polarig_v4l2_mock polarig_backend_v4l2 polarig_drivers polarig_common)
target_include_directories(polarig_v4l2_tests PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})

add_executable(polarig_v4l2_real_device_test real_device_test.cpp)
target_link_libraries(polarig_v4l2_real_device_test PRIVATE polarig_backend_v4l2 polarig_warnings)
add_test(NAME V4l2RealDevice.StreamsWithSoftwarePulses COMMAND polarig_v4l2_real_device_test)
set_tests_properties(V4l2RealDevice.StreamsWithSoftwarePulses PROPERTIES
  SKIP_RETURN_CODE 77 TIMEOUT 60 LABELS "hil;v4l2" RESOURCE_LOCK v4l2_device)
