polarig_add_test(daemon_unit_test SOURCES capture_flow_test.cpp command_queue_test.cpp rig_lock_test.cpp
  slurm_runner_test.cpp take_results_test.cpp LIBS polarig_daemon Threads::Threads
  LABELS unit)
