// polarig_client against the fake daemon: request/response matching with
// events in between, deadlines, a daemon that vanishes or talks nonsense.

#include "polarig/cli/client.h"

#include <gtest/gtest.h>

#include <chrono>
#include <csignal>

#include "fake_server.h"

namespace polarig::cli {
namespace {

using nlohmann::json;
using testing::FakeConnection;
using testing::FakeServer;
using SteadyClock = std::chrono::steady_clock;

constexpr Millis kGenerous{5000};

Client connected(const FakeServer& server) {
  Client c;
  CallResult r = c.connect(server.path(), kGenerous);
  EXPECT_TRUE(r.ok()) << r.detail;
  return c;
}

TEST(CliClient, CallReturnsResultAndSendsJsonRpcRequest) {
  FakeServer server;
  server.reply("rig.info", {{"name", "stage-a"}, {"api", 1}});
  Client c = connected(server);
  CallResult r = c.call("rig.info", json::object(), kGenerous);
  ASSERT_EQ(r.status, ClientStatus::kOk) << r.detail;
  EXPECT_EQ(r.result["name"], "stage-a");
  const auto reqs = server.requests();
  ASSERT_EQ(reqs.size(), 1u);
  EXPECT_EQ(reqs[0]["jsonrpc"], "2.0");
  EXPECT_EQ(reqs[0]["method"], "rig.info");
  EXPECT_TRUE(reqs[0]["params"].is_object());
  EXPECT_TRUE(reqs[0]["id"].is_number());
}

TEST(CliClient, NullParamsBecomeAnEmptyObject) {
  FakeServer server;
  server.reply("rig.status", json::object());
  Client c = connected(server);
  ASSERT_TRUE(c.call("rig.status", json(), kGenerous).ok());
  EXPECT_EQ(server.requests().at(0)["params"], json::object());
}

TEST(CliClient, EventsBeforeTheResponseAreSetAsideInOrder) {
  FakeServer server;
  server.on("capture.start", [](const json& req, FakeConnection& conn) {
    conn.event("take.started", {{"take_id", "t1"}, {"shots", 2}});
    conn.event("shot.completed", {{"take_id", "t1"}, {"shot", 0}});
    conn.result(req, {{"take_id", "t1"}});
    conn.event("shot.completed", {{"take_id", "t1"}, {"shot", 1}});
  });
  Client c = connected(server);
  CallResult r = c.call("capture.start", {{"expression", "smile"}}, kGenerous);
  ASSERT_TRUE(r.ok()) << r.detail;
  EXPECT_EQ(r.result["take_id"], "t1");
  EXPECT_EQ(c.queuedEvents(), 2u);
  EventResult e1 = c.nextEvent(kGenerous);
  EventResult e2 = c.nextEvent(kGenerous);
  EventResult e3 = c.nextEvent(kGenerous);
  ASSERT_TRUE(e1.ok() && e2.ok() && e3.ok());
  EXPECT_EQ(e1.params["type"], "take.started");
  EXPECT_EQ(e2.params["shot"], 0);
  EXPECT_EQ(e3.params["shot"], 1);
  EXPECT_EQ(e1.params["seq"].get<int>() + 1, e2.params["seq"].get<int>());
}

TEST(CliClient, ResponseWithAnotherIdIsSkipped) {
  FakeServer server;
  server.on("rig.status", [](const json& req, FakeConnection& conn) {
    conn.send(
        {{"jsonrpc", "2.0"}, {"id", req["id"].get<int>() + 100}, {"result", {{"stale", true}}}});
    conn.result(req, {{"state", "idle"}});
  });
  Client c = connected(server);
  CallResult r = c.call("rig.status", json::object(), kGenerous);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r.result, json({{"state", "idle"}}));
}

TEST(CliClient, ErrorObjectIsReturnedWithReason) {
  FakeServer server;
  server.on("session.open", [](const json& req, FakeConnection& conn) {
    conn.error(req, -32001, "A session is already open; close it first.", "session_open");
  });
  Client c = connected(server);
  CallResult r = c.call("session.open", {{"subject", "emily"}}, kGenerous);
  ASSERT_EQ(r.status, ClientStatus::kRpcError);
  EXPECT_EQ(r.error.code, -32001);
  EXPECT_EQ(r.error.message, "A session is already open; close it first.");
  EXPECT_EQ(r.error.reason(), "session_open");
}

TEST(CliClient, ErrorWithNullIdIsOurs) {
  FakeServer server;
  server.on("rig.info", [](const json&, FakeConnection& conn) {
    conn.send({{"jsonrpc", "2.0"},
               {"id", nullptr},
               {"error", {{"code", -32700}, {"message", "Parse error."}}}});
  });
  Client c = connected(server);
  CallResult r = c.call("rig.info", json::object(), kGenerous);
  ASSERT_EQ(r.status, ClientStatus::kRpcError);
  EXPECT_EQ(r.error.code, -32700);
  EXPECT_EQ(r.error.reason(), "");
}

TEST(CliClient, ResponseSplitAcrossWritesIsReassembled) {
  FakeServer server;
  server.on("rig.info", [](const json& req, FakeConnection& conn) {
    const std::string line =
        json({{"jsonrpc", "2.0"}, {"id", req["id"]}, {"result", {{"name", "x"}}}}).dump() + "\n";
    conn.sendRaw(line.substr(0, 7));
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    conn.sendRaw(line.substr(7));
  });
  Client c = connected(server);
  CallResult r = c.call("rig.info", json::object(), kGenerous);
  ASSERT_TRUE(r.ok()) << r.detail;
  EXPECT_EQ(r.result["name"], "x");
}

TEST(CliClient, CallTimesOutAndLateAnswerIsDiscarded) {
  FakeServer server;
  int slow_id = -1;
  server.on("capture.wait",
            [&](const json& req, FakeConnection&) { slow_id = req["id"].get<int>(); });
  server.on("rig.status", [&](const json& req, FakeConnection& conn) {
    // The answer to the call that gave up arrives first; it must not be
    // taken for this one's.
    conn.send({{"jsonrpc", "2.0"}, {"id", slow_id}, {"result", {{"status", "complete"}}}});
    conn.result(req, {{"state", "idle"}});
  });
  Client c = connected(server);
  const auto t0 = SteadyClock::now();
  CallResult r = c.call("capture.wait", {{"take_id", "t1"}}, Millis(200));
  const auto took = SteadyClock::now() - t0;
  EXPECT_EQ(r.status, ClientStatus::kTimeout);
  EXPECT_GE(took, Millis(190));
  EXPECT_LT(took, Millis(2000));
  CallResult r2 = c.call("rig.status", json::object(), kGenerous);
  ASSERT_TRUE(r2.ok()) << r2.detail;
  EXPECT_EQ(r2.result["state"], "idle");
}

TEST(CliClient, DaemonVanishingMidCallIsClosed) {
  FakeServer server;
  server.on("capture.abort", [](const json&, FakeConnection& conn) { conn.close(); });
  Client c = connected(server);
  const auto t0 = SteadyClock::now();
  CallResult r = c.call("capture.abort", json::object(), kGenerous);
  EXPECT_EQ(r.status, ClientStatus::kClosed);
  EXPECT_LT(SteadyClock::now() - t0, Millis(2000));
  EXPECT_FALSE(c.connected());
  EXPECT_EQ(c.call("rig.info", json::object(), kGenerous).status, ClientStatus::kClosed);
  EXPECT_EQ(c.nextEvent(Millis(10)).status, ClientStatus::kClosed);
}

TEST(CliClient, EventsQueuedBeforeCloseAreStillDelivered) {
  FakeServer server;
  server.on("events.subscribe", [](const json& req, FakeConnection& conn) {
    conn.result(req, {{"subscribed", json::array()}});
    conn.event("state.changed", {{"state", "capturing"}});
    conn.close();
  });
  Client c = connected(server);
  ASSERT_TRUE(c.call("events.subscribe", json::object(), kGenerous).ok());
  EventResult e = c.nextEvent(kGenerous);
  ASSERT_TRUE(e.ok());
  EXPECT_EQ(e.params["state"], "capturing");
  EXPECT_EQ(c.nextEvent(kGenerous).status, ClientStatus::kClosed);
}

TEST(CliClient, NextEventTimesOut) {
  FakeServer server;
  Client c = connected(server);
  ASSERT_TRUE(c.call("events.subscribe", json::object(), kGenerous).ok());
  const auto t0 = SteadyClock::now();
  EXPECT_EQ(c.nextEvent(Millis(150)).status, ClientStatus::kTimeout);
  EXPECT_GE(SteadyClock::now() - t0, Millis(140));
  EXPECT_EQ(c.nextEvent(Millis(0)).status, ClientStatus::kTimeout);
}

TEST(CliClient, NonJsonLineIsAProtocolError) {
  FakeServer server;
  server.on("rig.info",
            [](const json&, FakeConnection& conn) { conn.sendRaw("HTTP/1.1 400 Bad Request\n"); });
  Client c = connected(server);
  EXPECT_EQ(c.call("rig.info", json::object(), kGenerous).status, ClientStatus::kProtocolError);
}

TEST(CliClient, ConnectToMissingSocketFails) {
  Client c;
  CallResult r = c.connect("/tmp/polarig-cli-test-does-not-exist/polarigd.sock", Millis(500));
  EXPECT_EQ(r.status, ClientStatus::kConnectFailed);
  EXPECT_FALSE(r.detail.empty());
  EXPECT_FALSE(c.connected());
}

TEST(CliClient, ConnectToDeadSocketFileFails) {
  // A socket file nobody listens on (a daemon killed with SIGKILL).
  FakeServer server;
  const std::string stale = server.dir() + "/stale.sock";
  const int fd = ::socket(AF_UNIX, SOCK_STREAM, 0);
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  std::strncpy(addr.sun_path, stale.c_str(), sizeof(addr.sun_path) - 1);
  ASSERT_EQ(::bind(fd, reinterpret_cast<const sockaddr*>(&addr), sizeof(addr)), 0);
  ::close(fd);
  Client c;
  EXPECT_EQ(c.connect(stale, Millis(500)).status, ClientStatus::kConnectFailed);
}

TEST(CliClient, OverlongPathIsRefused) {
  Client c;
  EXPECT_EQ(c.connect("/tmp/" + std::string(200, 'a'), Millis(100)).status,
            ClientStatus::kConnectFailed);
}

TEST(CliClient, InterruptFlagEndsAWait) {
  FakeServer server;
  server.on("capture.wait", [](const json&, FakeConnection&) {});
  Client c = connected(server);
  volatile std::sig_atomic_t flag = 0;
  c.setInterruptFlag(&flag);
  std::thread raiser([&] {
    std::this_thread::sleep_for(Millis(100));
    flag = 1;
  });
  const auto t0 = SteadyClock::now();
  CallResult r = c.call("capture.wait", {{"take_id", "t1"}}, kGenerous);
  raiser.join();
  EXPECT_EQ(r.status, ClientStatus::kInterrupted);
  EXPECT_LT(SteadyClock::now() - t0, Millis(1500));
  EXPECT_EQ(c.nextEvent(kGenerous).status, ClientStatus::kInterrupted);
}

TEST(CliClient, MoveKeepsTheConnection) {
  FakeServer server;
  server.reply("rig.info", {{"name", "a"}});
  Client a = connected(server);
  Client b = std::move(a);
  EXPECT_FALSE(a.connected());  // NOLINT(bugprone-use-after-move): checking the moved-from state
  EXPECT_TRUE(b.call("rig.info", json::object(), kGenerous).ok());
}

}  // namespace
}  // namespace polarig::cli
