# Fuzz targets (docs/testing.md "Fuzzing"). Each target's source defines
# LLVMFuzzerTestOneInput; it is built two ways:
#  - always: fuzz_replay_<name>, the target plus replay_main.cpp, which feeds
#    every file of corpus/<name>/ to it once. A CTest case (label "fuzz"), so
#    the committed corpora run in every build, with any compiler.
#  - with POLARIG_FUZZ (clang only, preset "fuzz"): fuzz_<name>, linked with
#    libFuzzer, for fuzzing sessions (scripts/fuzz.sh).
function(polarig_fuzz_target name)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS" ${ARGN})
  set(corpus ${CMAKE_CURRENT_SOURCE_DIR}/corpus/${name})
  if(POLARIG_FUZZ)
    add_executable(fuzz_${name} ${ARG_SOURCES})
    target_link_libraries(fuzz_${name} PRIVATE ${ARG_LIBS} polarig_warnings)
    target_link_options(fuzz_${name} PRIVATE -fsanitize=fuzzer)
    set_target_properties(fuzz_${name} PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
  else()
    add_executable(fuzz_replay_${name} replay_main.cpp ${ARG_SOURCES})
    target_link_libraries(fuzz_replay_${name} PRIVATE ${ARG_LIBS} polarig_warnings)
    add_test(NAME fuzz_replay.${name} COMMAND fuzz_replay_${name} ${corpus})
    set_tests_properties(fuzz_replay.${name} PROPERTIES LABELS "fuzz" TIMEOUT 240)
  endif()
endfunction()

polarig_fuzz_target(protocol SOURCES protocol_fuzz.cpp
  LIBS polarig_protocol spdlog::spdlog Threads::Threads)
polarig_fuzz_target(rig_config SOURCES rig_config_fuzz.cpp LIBS polarig_config)
polarig_fuzz_target(take_json SOURCES take_json_fuzz.cpp
  LIBS polarig_storage polarig_reconstruction spdlog::spdlog)
