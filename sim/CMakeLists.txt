# Simulated back ends of every device role, sharing one simulated world
# (sim/README.md describes the model).
add_library(polarig_sim STATIC
  src/world.cpp
  src/lens.cpp
  src/board.cpp
  src/scene.cpp
  src/devices.cpp
  src/camera.cpp
  src/backends.cpp)
target_include_directories(polarig_sim PUBLIC include)
target_link_libraries(polarig_sim
  PUBLIC polarig_drivers nlohmann_json::nlohmann_json
  PRIVATE opencv_core opencv_imgcodecs opencv_aruco Eigen3::Eigen spdlog::spdlog polarig_warnings)
target_include_directories(polarig_sim SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
# Lets the per-pixel noise loop use vector sqrt (no errno for negative input,
# which cannot occur there).
target_compile_options(polarig_sim PRIVATE -fno-math-errno)

# Simulated protocol peers: real GigE Vision and Modbus endpoints whose state is
# the simulated world's, so the hardware back ends can drive a simulated stage.
foreach(peer gige modbus stage)
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${peer}/CMakeLists.txt)
    add_subdirectory(${peer})
  endif()
endforeach()
