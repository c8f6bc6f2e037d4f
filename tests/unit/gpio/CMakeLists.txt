# GPIO back ends: mocked-seam unit tests, plus hardware tests that skip (77)
# where there is no GPIO chip.
if(NOT TARGET polarig_backend_gpio)
  message(STATUS "polarig: gpio tests not built (no polarig_backend_gpio)")
  return()
endif()
polarig_add_test(polarig_gpio_tests
  SOURCES test_gpio_trigger.cpp test_gpio_lc.cpp
  LIBS polarig_backend_gpio polarig_drivers polarig_common)

add_executable(polarig_gpio_hw_test gpio_hw_test.cpp)
target_link_libraries(polarig_gpio_hw_test PRIVATE polarig_backend_gpio polarig_drivers polarig_common polarig_warnings)
foreach(mode probe pulse)
  add_test(NAME polarig_gpio_hw_${mode} COMMAND polarig_gpio_hw_test ${mode})
  set_tests_properties(polarig_gpio_hw_${mode} PROPERTIES SKIP_RETURN_CODE 77 LABELS "hw;gpio" TIMEOUT 60)
endforeach()
