# Benchmarks (not tests): scripts/bench.sh runs them and prints the figures;
# docs/benchmarks.md keeps the results with the machine they ran on.
foreach(b sequencer_bench frame_path_bench recon_bench sim_render_bench)
  add_executable(${b} ${b}.cpp)
  target_link_libraries(${b} PRIVATE polarig_config polarig_sequencer polarig_sim polarig_storage
    CLI11::CLI11 spdlog::spdlog polarig_warnings)
  set_target_properties(${b} PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
endforeach()
target_link_libraries(recon_bench PRIVATE polarig_reconstruction opencv_imgcodecs opencv_imgproc)

# An accuracy study (prints errors, not times): docs/reconstruction.md "Denoising".
add_executable(recon_filter_study recon_filter_study.cpp)
target_link_libraries(recon_filter_study PRIVATE polarig_reconstruction opencv_imgcodecs CLI11::CLI11
  polarig_warnings)
set_target_properties(recon_filter_study PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)

# polarigd under 64 clients on its socket (runs the polarigd built beside it).
add_executable(load_bench load_bench.cpp)
target_link_libraries(load_bench PRIVATE polarig_config polarig_sim polarig_client CLI11::CLI11
  nlohmann_json::nlohmann_json polarig_warnings)
set_target_properties(load_bench PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
add_dependencies(load_bench polarigd)

# Geometry speed (issue 10): refinement of 1 MP, a 2 x 12 MP take's geometry.
add_executable(geometry_bench geometry_bench.cpp)
target_link_libraries(geometry_bench PRIVATE polarig_geometry polarig_config polarig_sim opencv_imgcodecs
  opencv_imgproc opencv_calib3d opencv_aruco CLI11::CLI11 polarig_warnings)
set_target_properties(geometry_bench PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)

# Two runs' maps, byte for byte or within a tolerance (bench/slurm_vs_local.sh).
add_executable(map_diff map_diff.cpp)
target_link_libraries(map_diff PRIVATE opencv_core opencv_imgcodecs CLI11::CLI11 polarig_warnings)
set_target_properties(map_diff PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
