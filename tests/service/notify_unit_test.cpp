// ServiceNotifier against a fake NOTIFY_SOCKET in this process: the messages
// it sends, and a watchdog that pings only while its probe says alive.
#include <gtest/gtest.h>
#include <stdlib.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <filesystem>
#include <memory>

#include "notify_socket.h"
#include "service_notify.h"

namespace polarig::servicetest {
namespace {

using std::chrono::milliseconds;

class NotifierTest : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/polarig-notify.XXXXXX";
    ASSERT_NE(::mkdtemp(tmpl), nullptr);
    dir_ = tmpl;
    socket_ = std::make_unique<NotifySocket>(dir_ / "notify.sock");
    ::setenv("NOTIFY_SOCKET", socket_->path().c_str(), 1);
  }
  void TearDown() override {
    ::unsetenv("NOTIFY_SOCKET");
    ::unsetenv("WATCHDOG_USEC");
    ::unsetenv("WATCHDOG_PID");
    socket_.reset();
    std::filesystem::remove_all(dir_);
  }
  std::filesystem::path dir_;
  std::unique_ptr<NotifySocket> socket_;
};

#ifndef POLARIG_NO_LIBSYSTEMD

TEST_F(NotifierTest, ReadyAndStoppingCarryTheirStatus) {
  daemon::ServiceNotifier n;
  n.ready("rig up");
  auto m = socket_->next(milliseconds(2000));
  ASSERT_TRUE(m);
  EXPECT_TRUE(NotifySocket::hasLine(*m, "READY=1")) << *m;
  EXPECT_TRUE(NotifySocket::hasLine(*m, "STATUS=rig up")) << *m;
  n.stopping("bye");
  m = socket_->next(milliseconds(2000));
  ASSERT_TRUE(m);
  EXPECT_TRUE(NotifySocket::hasLine(*m, "STOPPING=1")) << *m;
}

TEST_F(NotifierTest, NoWatchdogUnlessTheManagerAsks) {
  daemon::ServiceNotifier n;
  EXPECT_EQ(n.watchdogTimeout().count(), 0);
  n.startWatchdog([](milliseconds) { return true; });
  EXPECT_FALSE(socket_->next(milliseconds(300)));
}

TEST_F(NotifierTest, WatchdogForAnotherProcessIsNotOurs) {
  ::setenv("WATCHDOG_USEC", "200000", 1);
  ::setenv("WATCHDOG_PID", std::to_string(::getpid() + 1).c_str(), 1);
  daemon::ServiceNotifier n;
  EXPECT_EQ(n.watchdogTimeout().count(), 0);
}

TEST_F(NotifierTest, WatchdogPingsOnlyWhileTheProbeSaysAlive) {
  ::setenv("WATCHDOG_USEC", "200000", 1);  // pings every 100 ms
  ::setenv("WATCHDOG_PID", std::to_string(::getpid()).c_str(), 1);
  std::atomic<bool> alive{true};
  std::atomic<int> probes{0};
  daemon::ServiceNotifier n;
  EXPECT_EQ(n.watchdogTimeout().count(), 200000);
  n.startWatchdog([&](milliseconds deadline) {
    EXPECT_LE(deadline.count(), 100);  // leaves time for the ping after a slow probe
    ++probes;
    return alive.load();
  });
  auto m = socket_->waitFor("WATCHDOG=1", milliseconds(5000));
  ASSERT_TRUE(m) << "no WATCHDOG=1 while alive";
  alive = false;
  // Drain what was sent before the probe turned, then expect silence while
  // the probe keeps being asked.
  const int asked = probes.load();
  while (socket_->next(milliseconds(600))) {
  }
  const int asked_before_silence = probes.load();
  EXPECT_FALSE(socket_->next(milliseconds(700))) << "pinged while the probe said dead";
  EXPECT_GT(probes.load(), asked_before_silence) << "the loop stopped probing";
  EXPECT_GE(asked_before_silence, asked);
  alive = true;
  EXPECT_TRUE(socket_->waitFor("WATCHDOG=1", milliseconds(5000))) << "no ping after recovery";
  n.stopWatchdog();
}

#else

TEST_F(NotifierTest, WithoutLibsystemdNothingIsSent) {
  daemon::ServiceNotifier n;
  n.ready("rig up");
  EXPECT_FALSE(socket_->next(milliseconds(300)));
}

#endif

TEST(SocketProbe, NoDaemonIsNotAlive) {
  EXPECT_FALSE(daemon::socketAnswersStatus("/tmp/polarig-no-such-dir/polarigd.sock", milliseconds(100)));
}

}  // namespace
}  // namespace polarig::servicetest
