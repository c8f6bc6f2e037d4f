// Bad input over the real socket: each gets the documented error, nothing
// appears outside the storage root, and the daemon lives on.
#include "daemon_fixture.h"

namespace polarig::simtest {
namespace {

class BadInputTest : public DaemonTest {
 protected:
  void TearDown() override {
    ASSERT_TRUE(daemon_->alive()) << daemon_->logText();  // the daemon lives on
    DaemonTest::TearDown();
  }
};

TEST_F(BadInputTest, MalformedJsonIsAParseError) {
  RawConn r(daemon_->socket());
  r.send("{\"jsonrpc\": \"2.0\", \"method\": \n");
  const json e = r.response();
  EXPECT_EQ(e.at("error").at("code"), -32700);
  EXPECT_TRUE(e.at("id").is_null());
  // The connection stays usable.
  r.send(R"({"jsonrpc":"2.0","id":7,"method":"rig.status"})" "\n");
  EXPECT_EQ(r.response().at("id"), 7);
}

TEST_F(BadInputTest, InvalidRequestsAreRefused) {
  RawConn r(daemon_->socket());
  for (const char* bad : {R"({"id":1,"method":"rig.info"})", R"({"jsonrpc":"1.0","id":1,"method":"rig.info"})",
                          R"({"jsonrpc":"2.0","id":1,"method":5})", R"("hello")", "42"}) {
    r.send(std::string(bad) + "\n");
    const json e = r.response();
    EXPECT_EQ(e.at("error").at("code"), -32600) << bad;
  }
}

TEST_F(BadInputTest, BatchesAreAnsweredAsJsonRpcDefines) {
  RawConn r(daemon_->socket());
  r.send(R"([{"jsonrpc":"2.0","id":1,"method":"rig.info"},{"jsonrpc":"2.0","method":"rig.status"},)"
         R"({"jsonrpc":"2.0","id":2,"method":"no.such"},{"foo":1}])" "\n");
  const json b = r.response();
  ASSERT_TRUE(b.is_array()) << b.dump();
  ASSERT_EQ(b.size(), 3u);  // the notification gets no response
  std::map<std::string, int> codes;
  for (const auto& x : b) {
    if (x.contains("result")) codes["result"]++;
    else codes[std::to_string(x.at("error").at("code").get<int>())]++;
  }
  EXPECT_EQ(codes["result"], 1);
  EXPECT_EQ(codes["-32601"], 1);
  EXPECT_EQ(codes["-32600"], 1);
  r.send("[]\n");
  EXPECT_EQ(r.response().at("error").at("code"), -32600);
}

TEST_F(BadInputTest, UnknownMethodAndWrongParams) {
  Conn c(daemon_->socket());
  EXPECT_EQ(c.err("rig.explode").at("code"), -32601);
  const json m = c.err("session.open");
  EXPECT_EQ(m.at("code"), -32602);
  EXPECT_EQ(m.at("data").at("reason"), "missing");
  EXPECT_EQ(m.at("data").at("field"), "subject");
  const json t = c.err("session.open", {{"subject", 12}});
  EXPECT_EQ(t.at("data").at("reason"), "wrong_type");
  EXPECT_EQ(c.err("capture.start", {{"expression", "x"}}).at("data").at("reason"), "no_session");
  c.ok("session.open", {{"subject", "emily"}});
  EXPECT_EQ(c.err("session.open", {{"subject", "other"}}).at("data").at("reason"), "session_open");
  EXPECT_EQ(c.err("capture.start", {{"expression", "x"}, {"protocol", "nope"}}).at("data").at("reason"),
            "unknown_protocol");
  EXPECT_EQ(c.err("capture.pause", {{"mode", "sideways"}}).at("code"), -32602);
  RawConn r(daemon_->socket());
  r.send(R"({"jsonrpc":"2.0","id":3,"method":"session.list","params":[1,2]})" "\n");
  EXPECT_EQ(r.response().at("error").at("code"), -32602);
}

TEST_F(BadInputTest, WaitTimeoutOutOfRangeIsAParamError) {
  Conn c(daemon_->socket());
  c.ok("session.open", {{"subject", "emily"}});
  const std::string id = c.ok("capture.start", {{"expression", "neutral"}}).at("take_id");
  // 9.3e9 s overflowed the deadline in nanoseconds and answered "timeout" at once.
  for (double bad : {9.3e9, 1e300, -1.0}) {
    const json e = c.err("capture.wait", {{"take_id", id}, {"timeout_s", bad}});
    EXPECT_EQ(e.at("code"), -32602) << bad;
    EXPECT_EQ(e.at("data").at("field"), "timeout_s") << bad;
  }
  EXPECT_EQ(c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 1e9}}, 60000).at("status"), "complete");
}

// Requests that touch the disk or a device run on one command thread in
// arrival order: pipelined without waiting, each sees the effect of the one
// before, and a parameter error is answered without waiting for them.
TEST_F(BadInputTest, PipelinedRequestsTakeEffectInOrder) {
  RawConn r(daemon_->socket());
  r.send(R"({"jsonrpc":"2.0","id":1,"method":"session.open","params":{"subject":"emily"}})" "\n"
         R"({"jsonrpc":"2.0","id":2,"method":"queue.add","params":{"items":[{"expression":"a"},{"expression":"b"}]}})" "\n"
         R"({"jsonrpc":"2.0","id":3,"method":"queue.remove","params":{"item_id":"q1"}})" "\n"
         R"({"jsonrpc":"2.0","id":4,"method":"queue.list"})" "\n"
         R"({"jsonrpc":"2.0","id":5,"method":"capture.start","params":{"expression":"smile"}})" "\n"
         R"({"jsonrpc":"2.0","id":6,"method":"capture.start","params":{}})" "\n");
  std::map<int, json> answers;
  for (int i = 0; i < 6; ++i) {
    const json a = r.response();
    ASSERT_TRUE(a.is_object()) << "answer " << i;
    answers[a.at("id").get<int>()] = a;
  }
  EXPECT_TRUE(answers[1].contains("result")) << answers[1].dump();
  EXPECT_EQ(answers[2].at("result").at("items").size(), 2u) << answers[2].dump();
  EXPECT_EQ(answers[3].at("result").at("removed"), "q1") << answers[3].dump();
  const json list = answers[4].at("result").at("items");
  ASSERT_EQ(list.size(), 1u) << answers[4].dump();
  EXPECT_EQ(list[0].at("item_id"), "q2");
  ASSERT_TRUE(answers[5].contains("result")) << answers[5].dump();  // the session was open by then
  EXPECT_EQ(answers[6].at("error").at("data").at("reason"), "missing");
  Conn c(daemon_->socket());
  c.ok("capture.wait", {{"take_id", answers[5].at("result").at("take_id")}, {"timeout_s", 60}}, 70000);
}

TEST_F(BadInputTest, NamesWithSlashesOrDotsCreateNothing) {
  Conn c(daemon_->socket());
  for (const char* bad : {"../evil", "a/b", "..", ".hidden", "-dash", "", "x y", "ümlaut",
                          "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa"}) {
    const json e = c.err("session.open", {{"subject", bad}});
    EXPECT_EQ(e.at("code"), -32602) << bad;
    EXPECT_EQ(e.at("data").at("reason"), "invalid_name") << bad;
  }
  c.ok("session.open", {{"subject", "emily"}});
  for (const char* bad : {"../../etc", "smile/1", "..", "/abs"}) {
    const json e = c.err("capture.start", {{"expression", bad}});
    EXPECT_EQ(e.at("data").at("reason"), "invalid_name") << bad;
  }
  // Only the one valid subject exists on disk.
  std::vector<std::string> top;
  for (const auto& e : fs::directory_iterator(daemon_->storage()))
    if (e.path().filename() != "polarigd.lock")  // the daemon's own (docs/session-format.md)
      top.push_back(e.path().filename().string());
  EXPECT_EQ(top, std::vector<std::string>{"emily"});
}

TEST_F(BadInputTest, LineOverOneMebibyteClosesOnlyThatConnection) {
  Conn bystander(daemon_->socket());
  bystander.ok("events.subscribe");
  RawConn r(daemon_->socket());
  std::string big = R"({"jsonrpc":"2.0","id":1,"method":"rig.info","params":{"pad":")";
  big += std::string((1 << 20) + 10, 'a');
  big += "\"}}\n";
  r.send(big);
  const json e = r.response();
  ASSERT_FALSE(e.is_null());
  EXPECT_EQ(e.at("error").at("code"), -32600);
  EXPECT_EQ(e.at("error").at("data").at("reason"), "message_too_large");
  EXPECT_TRUE(r.closedByPeer());
  bystander.ok("rig.status");
}

TEST_F(BadInputTest, ClientVanishingMidMessageHarmsNoOne) {
  Conn other(daemon_->socket());
  for (int i = 0; i < 20; ++i) {
    RawConn r(daemon_->socket());
    r.send(R"({"jsonrpc":"2.0","id":1,"method":"rig.st)");
    r.close();
  }
  {
    // Vanish with a response in flight.
    RawConn r(daemon_->socket());
    r.send(R"({"jsonrpc":"2.0","id":1,"method":"devices.list"})" "\n");
    r.close();
  }
  other.ok("rig.status");
}

TEST_F(BadInputTest, ThirtyTwoClientsAtOnce) {
  std::vector<std::thread> threads;
  std::atomic<int> good{0};
  for (int i = 0; i < 32; ++i)
    threads.emplace_back([&] {
      cli::Client c;
      if (!c.connect(daemon_->socket().string(), milliseconds(5000)).ok()) return;
      int n = 0;
      for (int k = 0; k < 20; ++k)
        if (c.call(k % 2 ? "rig.status" : "devices.list", json::object(), milliseconds(10000)).ok()) ++n;
      if (n == 20) ++good;
    });
  for (auto& t : threads) t.join();
  EXPECT_EQ(good.load(), 32);
}

TEST(DaemonStartup, SecondDaemonOnTheSameSocketIsRefused) {
  const fs::path dir = makeTempDir();
  Daemon first(dir);
  first.start();
  const pid_t pid = Daemon::spawn({POLARIGD_BINARY, "--socket", first.socket().string(), "--storage",
                                   (dir / "data2").string()}, dir / "second.log");
  int status = 0;
  ::waitpid(pid, &status, 0);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) != 0);
  std::ifstream in(dir / "second.log");
  const std::string log((std::istreambuf_iterator<char>(in)), {});
  EXPECT_NE(log.find(first.socket().string()), std::string::npos) << log;
  Conn c(first.socket());
  c.ok("rig.status");
  EXPECT_EQ(first.stop(), 0);
  fs::remove_all(dir);
}

TEST(DaemonStartup, BadConfigNamesTheFileAndTheField) {
  const fs::path dir = makeTempDir();
  const fs::path cfg = dir / "rig.json";
  std::ofstream(cfg) << R"({"name": "x", "leds": {"layout": "fibonacci", "count": 156},
    "devices": [{"id": "cam0", "kind": "camera", "backend": "sim",
                 "calibration": {"width": 640, "height": "tall", "fx": 1, "fy": 1}}]})";
  const pid_t pid = Daemon::spawn({POLARIGD_BINARY, "--config", cfg.string(), "--socket",
                                   (dir / "s.sock").string(), "--storage", (dir / "data").string()},
                                  dir / "log");
  int status = 0;
  ::waitpid(pid, &status, 0);
  EXPECT_TRUE(WIFEXITED(status));
  EXPECT_EQ(WEXITSTATUS(status), 2);
  std::ifstream in(dir / "log");
  const std::string log((std::istreambuf_iterator<char>(in)), {});
  EXPECT_NE(log.find(cfg.string()), std::string::npos) << log;
  EXPECT_NE(log.find("devices[0].calibration.height"), std::string::npos) << log;
  fs::remove_all(dir);
}

TEST(DaemonStartup, UnwritableStorageIsRefusedWithTheReason) {
  const fs::path dir = makeTempDir();
  std::ofstream(dir / "file") << "x";
  const pid_t pid = Daemon::spawn({POLARIGD_BINARY, "--socket", (dir / "s.sock").string(), "--storage",
                                   (dir / "file" / "data").string()}, dir / "log");
  int status = 0;
  ::waitpid(pid, &status, 0);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) != 0);
  std::ifstream in(dir / "log");
  const std::string log((std::istreambuf_iterator<char>(in)), {});
  EXPECT_NE(log.find("storage"), std::string::npos) << log;
  fs::remove_all(dir);
}

}  // namespace
}  // namespace polarig::simtest
