// Each networked aravis test runs in its own network namespace with its own
// loopback carrying 127.0.0.1 and aliases 127.0.0.2 .. 127.0.0.60. Why:
// Aravis binds a fake GigE camera only to an address that an interface
// carries (the host's lo has just 127.0.0.1), one camera per address; a
// private namespace gives each test process as many as it needs, and
// parallel tests (or other people's) never collide on UDP port 3956.
// Must run before any thread exists (namespaces are per thread).
// Thread-safety: thread-bound (call from main only).
#pragma once

#include <string>

namespace polarig::aravistest {

// Enters a private network namespace and brings up the addresses. Returns
// an empty string on success, else why not (no CAP_SYS_ADMIN, ...).
std::string enterPrivateLoopback();
// True after enterPrivateLoopback() succeeded.
bool privateLoopback();
// Why there is no private loopback (for skip messages).
const std::string& privateLoopbackProblem();

}  // namespace polarig::aravistest

// Skips the current test unless the private loopback is up.
#define POLARIG_REQUIRE_PRIVATE_LOOPBACK()                                                             \
  do {                                                                                                \
    if (!::polarig::aravistest::privateLoopback())                                                     \
      GTEST_SKIP() << "no private network namespace: " << ::polarig::aravistest::privateLoopbackProblem(); \
  } while (0)
