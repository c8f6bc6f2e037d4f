# JSON-RPC 2.0 server over the daemon's Unix socket (PROTOCOL.md).
add_library(polarig_protocol STATIC
  src/errors.cpp
  src/server.cpp)
target_include_directories(polarig_protocol PUBLIC include)
target_link_libraries(polarig_protocol
  PUBLIC polarig_common nlohmann_json::nlohmann_json
  PRIVATE spdlog::spdlog polarig_asio Threads::Threads polarig_warnings)
