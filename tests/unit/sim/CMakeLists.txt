# Unit tests of the sim module (fast: a few seconds in all).
set(_sim_test_libs polarig_sim polarig_geometry polarig_drivers polarig_common opencv_core opencv_imgcodecs opencv_imgproc opencv_calib3d opencv_aruco
  Eigen3::Eigen)
find_package(OpenEXR CONFIG QUIET)
if(OpenEXR_FOUND)
  list(APPEND _sim_test_libs OpenEXR::OpenEXR)
endif()
polarig_add_test(polarig_sim_tests
  SOURCES test_world.cpp test_scene.cpp test_camera.cpp test_faults.cpp test_board.cpp test_skin.cpp
  LIBS ${_sim_test_libs})
target_include_directories(polarig_sim_tests PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_include_directories(polarig_sim_tests SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
if(OpenEXR_FOUND)
  target_compile_definitions(polarig_sim_tests PRIVATE POLARIG_TEST_OPENEXR)
endif()
