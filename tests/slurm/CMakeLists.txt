# The slurm reconstruction runner against a real one-node Slurm cluster
# (packaging/slurm/one-node-cluster.sh): skipped (77) where Slurm cannot start.
add_test(NAME slurm_runner
  COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/slurm_runner_test.sh $<TARGET_FILE:polarigd> $<TARGET_FILE:polarig>
          ${PROJECT_SOURCE_DIR})
set_tests_properties(slurm_runner PROPERTIES LABELS "slurm" TIMEOUT 300 SKIP_RETURN_CODE 77 RUN_SERIAL TRUE)
