polarig_add_test(storage_tests
  SOURCES frame_writer_test.cpp session_store_test.cpp
  LIBS polarig_storage opencv_core opencv_imgcodecs nlohmann_json::nlohmann_json)
