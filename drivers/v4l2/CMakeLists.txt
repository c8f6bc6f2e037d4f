# V4L2 (UVC USB) camera back end over raw ioctl/mmap through a thin seam
# (polarig/drivers/v4l2/io.h); only the kernel headers are needed.
add_library(polarig_backend_v4l2 STATIC
  src/io.cpp
  src/params.cpp
  src/pulse_bus.cpp
  src/camera.cpp
  src/probe.cpp)
target_include_directories(polarig_backend_v4l2 PUBLIC include)
target_link_libraries(polarig_backend_v4l2 PUBLIC polarig_drivers
  PRIVATE spdlog::spdlog polarig_warnings)

# A mocked UVC camera behind the seam, for the unit and conformance tests.
if(POLARIG_BUILD_TESTS)
  add_library(polarig_v4l2_mock STATIC mock/mock_uvc.cpp)
  target_include_directories(polarig_v4l2_mock PUBLIC mock/include)
  target_link_libraries(polarig_v4l2_mock PUBLIC polarig_backend_v4l2 PRIVATE polarig_warnings)
endif()
