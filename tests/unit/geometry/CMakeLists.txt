polarig_add_test(geometry_tests
  SOURCES calibration_test.cpp undistort_test.cpp geometry_test.cpp
  LIBS polarig_geometry opencv_core opencv_imgcodecs opencv_imgproc opencv_calib3d opencv_aruco Eigen3::Eigen
       nlohmann_json::nlohmann_json)
target_compile_definitions(geometry_tests PRIVATE POLARIG_CLI_BINARY="$<TARGET_FILE:polarig>")
add_dependencies(geometry_tests polarig)
