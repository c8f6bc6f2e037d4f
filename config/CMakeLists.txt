# Rig config and capture protocols. The default simulated rig and the shipped
# protocols are compiled in, so polarigd runs with no file at all.
set(POLARIG_EMBEDDED_JSON
  ${CMAKE_CURRENT_SOURCE_DIR}/rig.sim.json
  ${CMAKE_CURRENT_SOURCE_DIR}/protocols/polarized-gradient-15.json
  ${CMAKE_CURRENT_SOURCE_DIR}/protocols/polarized-gradient-8.json
  ${CMAKE_CURRENT_SOURCE_DIR}/protocols/lambertian-3.json
  ${CMAKE_CURRENT_SOURCE_DIR}/protocols/charuco-calibration.json)
set(embedded_cpp ${CMAKE_CURRENT_BINARY_DIR}/embedded_config.cpp)
# A CMake list would split into several arguments; pass the files '|'-joined.
string(REPLACE ";" "|" embedded_arg "${POLARIG_EMBEDDED_JSON}")
add_custom_command(
  OUTPUT ${embedded_cpp}
  COMMAND ${CMAKE_COMMAND} -DOUT=${embedded_cpp} "-DFILES=${embedded_arg}"
          -P ${CMAKE_CURRENT_SOURCE_DIR}/embed.cmake
  DEPENDS ${POLARIG_EMBEDDED_JSON} ${CMAKE_CURRENT_SOURCE_DIR}/embed.cmake
  COMMENT "Embedding the default rig config and protocols"
  VERBATIM)

add_library(polarig_config STATIC src/rig_config.cpp ${embedded_cpp})
target_include_directories(polarig_config PUBLIC include PRIVATE src)
target_link_libraries(polarig_config PUBLIC polarig_drivers polarig_sequencer nlohmann_json::nlohmann_json
  PRIVATE polarig_warnings)
