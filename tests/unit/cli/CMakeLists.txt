# The cli module's tests: the client library and the `polarig` command
# against a fake daemon (fake_server.h) on a Unix socket in a temp dir.
polarig_add_test(polarig_cli_tests
  SOURCES client_test.cpp format_test.cpp command_test.cpp
  LIBS polarig_cli polarig_client Threads::Threads)
# command_test runs the built binary, so it must exist and be current.
target_compile_definitions(polarig_cli_tests PRIVATE POLARIG_BIN="$<TARGET_FILE:polarig>")
add_dependencies(polarig_cli_tests polarig)
