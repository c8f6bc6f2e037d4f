# JSON-RPC 2.0 server (PROTOCOL.md): the Unix socket, TCP and HTTP/WebSocket
# (Boost.Beast) transports over one method table; /files previews (OpenCV).
add_library(polarig_protocol STATIC
  src/errors.cpp
  src/server.cpp
  src/stream_connection.cpp
  src/http.cpp
  src/files.cpp
  src/tokens.cpp)
target_include_directories(polarig_protocol PUBLIC include ${OpenCV_INCLUDE_DIRS})
target_link_libraries(polarig_protocol
  PUBLIC polarig_common nlohmann_json::nlohmann_json
  PRIVATE spdlog::spdlog polarig_asio opencv_core opencv_imgcodecs opencv_imgproc Threads::Threads polarig_warnings)
