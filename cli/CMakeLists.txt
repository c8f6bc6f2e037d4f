# Owned by the cli module.
#   polarig_client  the blocking JSON-RPC client for polarigd (Unix socket, TCP, WebSocket)
#   polarig_cli     the `polarig` command as a library (parsing, formatting,
#                   commands), linked by the executable and by the tests
#   polarig         the executable, in ${CMAKE_BINARY_DIR}/bin

add_library(polarig_client STATIC src/client.cpp)
target_include_directories(polarig_client PUBLIC include)
target_link_libraries(polarig_client PUBLIC nlohmann_json::nlohmann_json PRIVATE polarig_asio polarig_warnings)

add_library(polarig_cli STATIC src/app.cpp src/batch.cpp src/format.cpp src/watch.cpp)
target_include_directories(polarig_cli PUBLIC include PRIVATE src)
target_compile_definitions(polarig_cli PRIVATE POLARIG_VERSION="${PROJECT_VERSION}")
# socket_path.h is header-only; take polarig_common's include directory
# without linking its compiled parts, so the CLI builds whatever state the
# rest of common is in.
target_include_directories(polarig_cli PRIVATE $<TARGET_PROPERTY:polarig_common,INTERFACE_INCLUDE_DIRECTORIES>)
target_link_libraries(polarig_cli PUBLIC polarig_client PRIVATE polarig_reconstruction polarig_geometry CLI11::CLI11 polarig_warnings)

add_executable(polarig src/main.cpp)
target_link_libraries(polarig PRIVATE polarig_cli polarig_warnings)
set_target_properties(polarig PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
