// GoogleTest main that exits 77 when every test that ran was skipped (a
// missing socat, pymodbus or mbpoll), so CTest's SKIP_RETURN_CODE reports a
// skip with its reason rather than a pass.
#include <gtest/gtest.h>

int main(int argc, char** argv) {
  ::testing::InitGoogleTest(&argc, argv);
  const int rc = RUN_ALL_TESTS();
  const auto* u = ::testing::UnitTest::GetInstance();
  if (rc == 0 && u->test_to_run_count() > 0 && u->skipped_test_count() == u->test_to_run_count()) return 77;
  return rc;
}
