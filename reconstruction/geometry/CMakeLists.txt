# Geometry (issue 10): ChArUco calibration, stereo, positions refined by the
# normal maps (Nehab et al. 2005), meshes. Like the reconstruction core it
# depends on common, OpenCV, Eigen and nlohmann_json only.
add_library(polarig_geometry STATIC
  src/camera_model.cpp
  src/calibration.cpp
  src/stereo.cpp
  src/refine.cpp
  src/geometry_take.cpp)
target_include_directories(polarig_geometry PUBLIC include ${OpenCV_INCLUDE_DIRS})
target_link_libraries(polarig_geometry
  PUBLIC polarig_common polarig_reconstruction nlohmann_json::nlohmann_json opencv_core
  PRIVATE opencv_imgcodecs opencv_imgproc opencv_calib3d opencv_aruco Eigen3::Eigen Threads::Threads
          polarig_warnings)
