# The sequencer: plans a take from device latencies and runs it on its own
# thread, on absolute deadlines of an injected clock.
add_library(polarig_sequencer STATIC
  src/plan.cpp
  src/sequencer.cpp)
target_include_directories(polarig_sequencer PUBLIC include)
target_link_libraries(polarig_sequencer PUBLIC polarig_drivers
  PRIVATE spdlog::spdlog polarig_warnings)
