polarig_add_test(polarig_drivers_tests
  SOURCES link_supervisor_test.cpp buffer_pool_test.cpp
  LIBS polarig_drivers)
