polarig_add_test(config_tests
  SOURCES config_test.cpp
  LIBS polarig_config nlohmann_json::nlohmann_json)
