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
# The refinement's conjugate gradient runs its sparse products on all
# threads with OpenMP (GCC's libgomp, part of the compiler; clang: libomp-dev).
# Off under ThreadSanitizer: libgomp is not instrumented (false reports).
option(POLARIG_OPENMP "Parallel conjugate gradient in the geometry refinement (OpenMP)" ON)
if(POLARIG_OPENMP AND NOT CMAKE_CXX_FLAGS MATCHES "sanitize=thread")
  find_package(OpenMP COMPONENTS CXX)
  if(OpenMP_CXX_FOUND)
    target_link_libraries(polarig_geometry PRIVATE OpenMP::OpenMP_CXX)
    target_compile_definitions(polarig_geometry PRIVATE POLARIG_OPENMP)
  endif()
endif()
