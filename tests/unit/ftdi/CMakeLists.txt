# FTDI trigger: mocked-seam unit tests, plus hardware tests that skip (77)
# where there is no USB bus or no FTDI device.
if(NOT TARGET polarig_backend_ftdi)
  message(STATUS "polarig: ftdi tests not built (no polarig_backend_ftdi)")
  return()
endif()
polarig_add_test(polarig_ftdi_tests
  SOURCES test_ftdi_trigger.cpp
  LIBS polarig_backend_ftdi polarig_drivers polarig_common PkgConfig::LIBUSB)

add_executable(polarig_ftdi_hw_test ftdi_hw_test.cpp)
target_link_libraries(polarig_ftdi_hw_test PRIVATE polarig_backend_ftdi polarig_drivers polarig_common polarig_warnings)
foreach(mode probe pulse)
  add_test(NAME polarig_ftdi_hw_${mode} COMMAND polarig_ftdi_hw_test ${mode})
  set_tests_properties(polarig_ftdi_hw_${mode} PROPERTIES SKIP_RETURN_CODE 77 LABELS "hw;ftdi" TIMEOUT 60)
endforeach()
