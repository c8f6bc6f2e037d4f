polarig_add_test(protocol_errors_test SOURCES errors_test.cpp LIBS polarig_protocol LABELS unit)
polarig_add_test(protocol_server_test SOURCES server_test.cpp LIBS polarig_protocol Threads::Threads
  LABELS unit)
