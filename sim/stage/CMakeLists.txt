# The simulated protocol peers polarigd hosts on its sim World when the rig
# config's "sim.peers" asks for them: so the real Modbus (and GigE Vision)
# back ends can drive the simulated stage end to end.
add_library(polarig_sim_stage STATIC src/peers.cpp)
target_include_directories(polarig_sim_stage PUBLIC include)
target_link_libraries(polarig_sim_stage PUBLIC polarig_sim nlohmann_json::nlohmann_json
  PRIVATE spdlog::spdlog polarig_warnings)
foreach(peer modbus gige)
  if(TARGET polarig_sim_${peer})
    string(TOUPPER ${peer} upper)
    target_link_libraries(polarig_sim_stage PRIVATE polarig_sim_${peer})
    target_compile_definitions(polarig_sim_stage PRIVATE POLARIG_HAVE_SIM_${upper}=1)
  endif()
endforeach()
