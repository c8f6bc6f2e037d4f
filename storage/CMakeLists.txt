# Storage: the session/take layout of SESSION_FORMAT.md and the frame writer.
add_library(polarig_storage STATIC
  src/frame_writer.cpp
  src/session_store.cpp)
target_include_directories(polarig_storage PUBLIC include)
target_link_libraries(polarig_storage
  PUBLIC polarig_drivers nlohmann_json::nlohmann_json
  PRIVATE opencv_core opencv_imgcodecs spdlog::spdlog polarig_warnings)
