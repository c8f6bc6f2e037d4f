# The network transports (TCP, HTTP, WebSocket) on real 127.0.0.1 listeners.
polarig_add_test(net_test SOURCES net_test.cpp
  LIBS polarig_protocol polarig_asio opencv_core opencv_imgcodecs Threads::Threads LABELS unit)
target_include_directories(net_test PRIVATE ${OpenCV_INCLUDE_DIRS})
