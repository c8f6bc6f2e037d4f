# polarigd: joins every module. The service library is linked by the tests too.
add_library(polarig_daemon STATIC src/capture_service.cpp src/methods.cpp src/reconstruction_worker.cpp
  src/worker.cpp)
target_include_directories(polarig_daemon PUBLIC src)
target_compile_definitions(polarig_daemon PUBLIC POLARIG_VERSION="${PROJECT_VERSION}")
target_link_libraries(polarig_daemon PUBLIC polarig_config polarig_sequencer polarig_storage
  polarig_protocol polarig_sim polarig_drivers polarig_reconstruction spdlog::spdlog PRIVATE polarig_warnings)

add_executable(polarigd src/main.cpp)
target_link_libraries(polarigd PRIVATE polarig_daemon CLI11::CLI11 polarig_warnings)
set_target_properties(polarigd PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
