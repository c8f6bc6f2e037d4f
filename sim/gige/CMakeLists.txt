# A simulated GigE Vision camera: Aravis's fake GV camera on a loopback
# address, emitting the sim camera's renderings. Needs aravis-0.8.
if(NOT ARAVIS_FOUND)
  message(STATUS "polarig: aravis-0.8 not found: sim/gige (simulated GigE Vision camera) is not built")
  return()
endif()

add_library(polarig_sim_gige STATIC src/fake_gige_camera.cpp)
target_include_directories(polarig_sim_gige PUBLIC include)
target_link_libraries(polarig_sim_gige
  PUBLIC polarig_sim polarig_drivers
  PRIVATE PkgConfig::ARAVIS spdlog::spdlog polarig_warnings)
