polarig_add_test(polarig_sequencer_tests
  SOURCES plan_test.cpp sequencer_test.cpp stub_rig.cpp
  LIBS polarig_sequencer)
