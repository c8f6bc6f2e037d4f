// gtest main for the networked aravis tests: private loopback first.
#include <cstdio>
#include <cstring>
#include <string>

#include <gtest/gtest.h>

#include "private_loopback.h"

int main(int argc, char** argv) {
  // Listing tests (CTest discovery) needs no network.
  bool listing = false;
  for (int i = 1; i < argc; ++i) listing = listing || std::strcmp(argv[i], "--gtest_list_tests") == 0;
  if (!listing) {
    const std::string why = polarig::aravistest::enterPrivateLoopback();
    if (!why.empty()) std::fprintf(stderr, "private loopback unavailable (%s): networked tests skip\n", why.c_str());
  }
  ::testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
