add_library(polarig_common STATIC
  src/clock.cpp
  src/pattern.cpp
  src/files.cpp
  src/pi_mutex.cpp)
target_include_directories(polarig_common PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>)
target_link_libraries(polarig_common PUBLIC Threads::Threads PRIVATE polarig_warnings)
