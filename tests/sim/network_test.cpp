// polarigd on the embedded simulated rig with its network listeners
// (PROTOCOL.md 1.1 "Transport"): refused at start for a tokens file others
// may read and for a listener without tokens; a viewer refused every
// changing method the daemon registers (rig.info "methods"), over the
// WebSocket and TCP; the polarig CLI doing a whole capture over tcp:// and
// ws:// with a token file.
#include <sys/stat.h>

#include <fstream>

#include "daemon_fixture.h"

namespace polarig::simtest {
namespace {

constexpr char kOperatorToken[] = "sim-operator-token-0123456789";
constexpr char kViewerToken[] = "sim-viewer-token-0123456789ab";

class NetworkTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = makeTempDir();
    tokens_ = dir_ / "tokens";
    std::ofstream(tokens_) << "operator " << kOperatorToken << "\nviewer " << kViewerToken << "\n";
    ::chmod(tokens_.c_str(), 0600);
    std::ofstream(dir_ / "operator.token") << kOperatorToken << "\n";
    std::ofstream(dir_ / "viewer.token") << "viewer " << kViewerToken << "\n";  // a tokens-file line works too
    daemon_ = std::make_unique<Daemon>(dir_);
  }
  void TearDown() override {
    daemon_.reset();
    fs::remove_all(dir_);
  }

  // polarigd with a config that turns on both listeners on free ports; the
  // ports come back from rig.info "listeners".
  void startWithListeners() {
    std::ifstream in(POLARIG_SIM_RIG_CONFIG);
    json rig = json::parse(in);
    rig["server"] = {{"tcp", "127.0.0.1:0"}, {"http", "127.0.0.1:0"}};
    rig["auth"] = {{"tokens_file", tokens_.string()}};
    std::ofstream(dir_ / "rig.json") << rig.dump(2);
    daemon_->start({"--config", (dir_ / "rig.json").string()});
    Conn unix_conn(daemon_->socket());
    info_ = unix_conn.ok("rig.info");
    tcp_ = info_["listeners"].value("tcp", std::string());
    http_ = info_["listeners"].value("http", std::string());
    ASSERT_FALSE(tcp_.empty()) << info_.dump();
    ASSERT_FALSE(http_.empty()) << info_.dump();
    EXPECT_EQ(info_["role"], "operator");  // the Unix socket needs no token
  }

  // Runs polarigd to its exit; returns the status and the log.
  std::pair<int, std::string> runToExit(const std::vector<std::string>& extra) {
    std::vector<std::string> args = {POLARIGD_BINARY, "--socket", daemon_->socket().string(), "--storage",
                                     daemon_->storage().string()};
    args.insert(args.end(), extra.begin(), extra.end());
    const fs::path log = dir_ / "exit.log";
    const pid_t pid = Daemon::spawn(args, log);
    int status = 0;
    for (int i = 0; i < 800 && ::waitpid(pid, &status, WNOHANG) != pid; ++i) std::this_thread::sleep_for(milliseconds(25));
    if (!WIFEXITED(status)) {
      ::kill(pid, SIGKILL);
      ::waitpid(pid, &status, 0);
      return {-1, "did not exit"};
    }
    std::ifstream in(log);
    return {WEXITSTATUS(status), std::string(std::istreambuf_iterator<char>(in), {})};
  }

  // The polarig command with its output.
  std::pair<int, std::string> polarig(const std::vector<std::string>& args) {
    std::vector<std::string> argv = {POLARIG_CLI_BINARY};
    argv.insert(argv.end(), args.begin(), args.end());
    const fs::path out = dir_ / "cli.out";
    fs::remove(out);
    const pid_t pid = Daemon::spawn(argv, out);
    int status = 0;
    for (int i = 0; i < 2400 && ::waitpid(pid, &status, WNOHANG) != pid; ++i) std::this_thread::sleep_for(milliseconds(25));
    std::ifstream in(out);
    return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, std::string(std::istreambuf_iterator<char>(in), {})};
  }

  cli::Client loggedIn(const std::string& url, const std::string& token) {
    std::string error;
    auto endpoint = cli::parseEndpoint(url, error);
    EXPECT_TRUE(endpoint.has_value()) << error;
    cli::Client c;
    auto r = c.connect(*endpoint, milliseconds(5000));
    EXPECT_TRUE(r.ok()) << r.detail;
    auto login = c.login(token, milliseconds(5000));
    EXPECT_TRUE(login.ok()) << login.error.message;
    return c;
  }

  fs::path dir_, tokens_;
  std::unique_ptr<Daemon> daemon_;
  json info_;
  std::string tcp_, http_;
};

TEST_F(NetworkTest, TokensFileOthersMayReadIsRefusedAtStartNamingIt) {
  ::chmod(tokens_.c_str(), 0644);
  auto [status, log] = runToExit({"--http", "127.0.0.1:0", "--tokens", tokens_.string()});
  EXPECT_EQ(status, 2) << log;
  EXPECT_NE(log.find(tokens_.string()), std::string::npos) << log;
  EXPECT_NE(log.find("0644"), std::string::npos) << log;
  EXPECT_EQ(log.find(kOperatorToken), std::string::npos) << "a token must never be printed";
  EXPECT_FALSE(fs::exists(daemon_->socket())) << "refused before the socket appears";
}

TEST_F(NetworkTest, ListenerWithoutTokensOrWithABadAddressIsAConfigError) {
  auto [status, log] = runToExit({"--http", "127.0.0.1:0"});
  EXPECT_EQ(status, 2) << log;
  EXPECT_NE(log.find("server.http"), std::string::npos) << log;
  EXPECT_NE(log.find("auth.tokens_file"), std::string::npos) << log;
  auto [bad_status, bad_log] = runToExit({"--http", "example.org:80", "--tokens", tokens_.string()});
  EXPECT_EQ(bad_status, 2) << bad_log;
  EXPECT_NE(bad_log.find("server.http"), std::string::npos) << bad_log;
}

TEST_F(NetworkTest, ViewerIsRefusedEveryChangingMethodTheDaemonRegisters) {
  startWithListeners();
  std::vector<std::string> changing;
  for (const auto& [name, access] : info_["methods"].items())
    if (access != "read") changing.push_back(name);
  // The ones PROTOCOL.md names, at least.
  for (const char* m : {"session.open", "session.close", "capture.start", "capture.abort", "capture.pause",
                        "queue.add", "queue.start", "queue.continue", "devices.set", "sim.fault", "lock.acquire",
                        "lock.release"})
    EXPECT_NE(std::find(changing.begin(), changing.end(), m), changing.end()) << m;
  for (const char* m : {"rig.status", "rig.info", "devices.list", "session.get", "session.list", "queue.list",
                        "capture.wait", "events.subscribe"})
    EXPECT_EQ(info_["methods"].value(m, ""), "read") << m;

  auto ws = loggedIn("ws://" + http_, kViewerToken);
  auto tcp = loggedIn("tcp://" + tcp_, kViewerToken);
  for (auto* c : {&ws, &tcp}) {
    for (const auto& m : changing) {
      auto r = c->call(m, json::object(), milliseconds(5000));
      EXPECT_EQ(r.status, cli::ClientStatus::kRpcError) << m;
      EXPECT_EQ(r.error.code, -32005) << m << " " << r.error.message;
      EXPECT_EQ(r.error.reason(), "read_only") << m;
    }
    auto st = c->call("rig.status", json::object(), milliseconds(5000));
    ASSERT_TRUE(st.ok());
    EXPECT_EQ(st.result["role"], "viewer");
  }
  Conn unix_conn(daemon_->socket());
  EXPECT_TRUE(unix_conn.ok("session.list")["sessions"].empty()) << "nothing was changed";
}

TEST_F(NetworkTest, CliCapturesOverTcpAndWebSocket) {
  startWithListeners();
  const std::string op = (dir_ / "operator.token").string();
  const std::string viewer = (dir_ / "viewer.token").string();
  auto [rc_open, out_open] = polarig({"--connect", "tcp://" + tcp_, "--token-file", op, "session", "open", "emily"});
  ASSERT_EQ(rc_open, 0) << out_open;
  auto [rc_cap, out_cap] = polarig({"--connect", "ws://" + http_, "--token-file", op, "--timeout", "60", "capture",
                                    "start", "neutral", "--wait"});
  EXPECT_EQ(rc_cap, 0) << out_cap;
  auto [rc_list, out_list] = polarig({"--connect", "ws://" + http_, "--token-file", viewer, "--json", "session", "get"});
  ASSERT_EQ(rc_list, 0) << out_list;
  EXPECT_NE(out_list.find("neutral"), std::string::npos) << out_list;
  auto [rc_refused, out_refused] =
      polarig({"--connect", "ws://" + http_, "--token-file", viewer, "capture", "start", "smile"});
  EXPECT_EQ(rc_refused, 1) << out_refused;
  EXPECT_NE(out_refused.find("read_only"), std::string::npos) << out_refused;
  auto [rc_close, out_close] = polarig({"--connect", "tcp://" + tcp_, "--token-file", op, "session", "close"});
  EXPECT_EQ(rc_close, 0) << out_close;
  auto [rc_none, out_none] = polarig({"--connect", "tcp://" + tcp_, "rig", "status"});
  EXPECT_EQ(rc_none, 2) << out_none;
  EXPECT_NE(out_none.find("--token-file"), std::string::npos) << out_none;
  std::ofstream(dir_ / "wrong.token") << "wrong-token-000000000000\n";
  auto [rc_bad, out_bad] =
      polarig({"--connect", "tcp://" + tcp_, "--token-file", (dir_ / "wrong.token").string(), "rig", "status"});
  EXPECT_EQ(rc_bad, 1) << out_bad;
  EXPECT_NE(out_bad.find("bad_token"), std::string::npos) << out_bad;
  EXPECT_EQ(daemon_->logText().find(kOperatorToken), std::string::npos) << "a token must never be logged";
  EXPECT_EQ(daemon_->logText().find("wrong-token-000000000000"), std::string::npos);
}

}  // namespace
}  // namespace polarig::simtest
