add_library(polarig_common STATIC
  src/clock.cpp
  src/pattern.cpp
  src/files.cpp)
target_include_directories(polarig_common PUBLIC include)
target_link_libraries(polarig_common PUBLIC Threads::Threads PRIVATE polarig_warnings)
