# Reconstruction core: separation, albedo and normal maps (issue 3).
# Depends on common, OpenCV, OpenEXR (the maps' writer), Eigen and nlohmann_json only: no driver, sim or
# daemon code, so offline tools can use it on its own.
add_library(polarig_reconstruction STATIC
  src/adaptive_filter.cpp
  src/gaussian.cpp
  src/map_io.cpp
  src/plan.cpp
  src/recon_camera.cpp
  src/specular_exponent.cpp
  src/take_io.cpp
  src/undistort.cpp)
target_include_directories(polarig_reconstruction PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> ${OpenCV_INCLUDE_DIRS})
target_link_libraries(polarig_reconstruction
  PUBLIC polarig_common nlohmann_json::nlohmann_json opencv_core
  PRIVATE opencv_imgcodecs opencv_imgproc opencv_calib3d OpenEXR::OpenEXR Eigen3::Eigen Threads::Threads polarig_warnings)
# The per-pixel loops: at -O2 g++ 12 only vectorises loops whose trip count
# is a known multiple of the vector width (the "very cheap" cost model);
# -O3 lets it vectorise our row chunks, and -fno-math-errno lets sqrt become
# one instruction instead of a call that sets errno.
set_source_files_properties(src/recon_camera.cpp src/gaussian.cpp PROPERTIES COMPILE_OPTIONS "-O3;-fno-math-errno")
add_subdirectory(geometry)
