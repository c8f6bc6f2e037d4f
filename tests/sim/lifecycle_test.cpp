// The daemon's life around its takes: signals an operator or a service
// manager sends, a second daemon on the same storage, start-up failures,
// file modes, and reconstructions a killed daemon left pending.
#include <sys/stat.h>

#include <fstream>

#include "daemon_fixture.h"

namespace polarig::simtest {
namespace {

// Waits (bounded) for `pid` to exit; its exit status, or -1 after killing it.
// Meanwhile watches `socket`: `socket_seen` says whether it ever existed.
int waitExit(pid_t pid, int timeout_ms, const fs::path& socket, bool& socket_seen) {
  socket_seen = false;
  const auto deadline = std::chrono::steady_clock::now() + milliseconds(timeout_ms);
  while (std::chrono::steady_clock::now() < deadline) {
    int status = 0;
    if (fs::exists(socket)) socket_seen = true;
    if (::waitpid(pid, &status, WNOHANG) == pid) return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
    std::this_thread::sleep_for(milliseconds(5));
  }
  ::kill(pid, SIGKILL);
  ::waitpid(pid, nullptr, 0);
  return -1;
}

std::string readText(const fs::path& p) {
  std::ifstream in(p);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

using LifecycleTest = DaemonTest;

TEST_F(LifecycleTest, SignalsSentByHabitDoNotStopATake) {
  Conn c(daemon_->socket());
  c.ok("session.open", {{"subject", "emily"}});
  const json t = c.ok("capture.start", {{"expression", "smile"}});
  for (int sig : {SIGHUP, SIGUSR1, SIGUSR2, SIGPIPE, SIGTSTP, SIGTTOU, SIGTTIN, SIGUSR2}) {
    ASSERT_EQ(::kill(daemon_->pid(), sig), 0);
    std::this_thread::sleep_for(milliseconds(10));
  }
  const json r = c.ok("capture.wait", {{"take_id", t["take_id"]}, {"timeout_s", 120}}, 130000);
  EXPECT_EQ(r["status"], "complete") << r.dump();
  EXPECT_EQ(r["shots"], t["shots"]);
  ASSERT_TRUE(daemon_->alive());
  c.ok("rig.status");  // still answering
  const std::string log = daemon_->logText();
  EXPECT_NE(log.find("SIGHUP: polarigd does not reload its config while running"), std::string::npos) << log;
  EXPECT_NE(log.find("SIGUSR1: state "), std::string::npos) << log;
  EXPECT_NE(log.find("SIGUSR2: log level now info"), std::string::npos) << log;
  EXPECT_NE(log.find("SIGUSR2: log level now debug"), std::string::npos) << log;
  EXPECT_NE(log.find("SIGTSTP ignored"), std::string::npos) << log;
  const json m = readJson(fs::path(r["path"].get<std::string>()) / "take.json");
  EXPECT_EQ(m["status"], "complete");
}

TEST_F(LifecycleTest, ASecondDaemonOnTheSameStorageExitsWithoutTouchingIt) {
  Conn c(daemon_->socket());
  c.ok("session.open", {{"subject", "emily"}});
  const json t = c.ok("capture.start", {{"expression", "smile"}});
  // The second daemon starts while the first one's take is capturing.
  const fs::path other = makeTempDir();
  const pid_t second = Daemon::spawn({POLARIGD_BINARY, "--socket", (other / "other.sock").string(), "--storage",
                                      daemon_->storage().string()},
                                     other / "second.log");
  bool socket_seen = false;
  EXPECT_EQ(waitExit(second, 60000, other / "other.sock", socket_seen), 2);
  EXPECT_FALSE(socket_seen);
  const std::string log = readText(other / "second.log");
  EXPECT_NE(log.find("storage root " + daemon_->storage().string() + " is in use by process " +
                     std::to_string(daemon_->pid())),
            std::string::npos)
      << log;
  EXPECT_EQ(log.find("recovered"), std::string::npos) << log;
  fs::remove_all(other);

  const json r = c.ok("capture.wait", {{"take_id", t["take_id"]}, {"timeout_s", 120}}, 130000);
  EXPECT_EQ(r["status"], "complete") << r.dump();
  const fs::path take = r["path"].get<std::string>();
  const json m = readJson(take / "take.json");
  EXPECT_EQ(m["status"], "complete");
  EXPECT_FALSE(m.contains("recovered_at"));
  const json s = readJson(take.parent_path().parent_path() / "session.json");
  EXPECT_EQ(s["closed"], false);  // the first daemon's session is still open
  c.ok("session.close");
}

TEST_F(LifecycleTest, CapturesAreReadableByOwnerAndGroupOnly) {
  Conn c(daemon_->socket());
  c.ok("session.open", {{"subject", "emily"}});
  const json t = c.ok("capture.start", {{"expression", "smile"}});
  // Until its reconstruction ended (recon/ is written through OpenCV, whose
  // files follow the daemon's umask).
  json r;
  for (int i = 0; i < 600; ++i) {
    r = c.ok("capture.wait", {{"take_id", t["take_id"]}, {"timeout_s", 120}}, 130000);
    if (!r["qc"].is_object() || r["qc"].value("state", "") != "pending") break;
    std::this_thread::sleep_for(milliseconds(100));
  }
  ASSERT_EQ(r["qc"].value("state", ""), "done") << r.dump();
  std::size_t files = 0, dirs = 0;
  for (const auto& e : fs::recursive_directory_iterator(daemon_->storage())) {
    if (e.is_symlink()) continue;
    const unsigned mode = static_cast<unsigned>(fs::status(e.path()).permissions()) & 07777u;
    if (e.is_directory()) {
      EXPECT_EQ(mode, 0750u) << e.path();
      ++dirs;
    } else if (e.is_regular_file()) {
      EXPECT_EQ(mode, 0640u) << e.path();
      ++files;
    }
  }
  EXPECT_GT(files, 30u);  // 30 frames, manifests, truth, recon maps
  EXPECT_GT(dirs, 6u);
}

TEST_F(LifecycleTest, AReconstructionAKilledDaemonLeftPendingIsDoneAfterTheRestart) {
  Conn c(daemon_->socket());
  c.ok("session.open", {{"subject", "emily"}});
  const json t = c.ok("capture.start", {{"expression", "smile"}});
  const json r = c.ok("capture.wait", {{"take_id", t["take_id"]}, {"timeout_s", 120}}, 130000);
  ASSERT_EQ(r["status"], "complete");
  ASSERT_EQ(r["qc"], json({{"state", "pending"}}));
  daemon_->stop(SIGKILL);  // while its reconstruction runs (seconds at 1024 x 768)
  const fs::path take = r["path"].get<std::string>();
  ASSERT_EQ(readJson(take / "take.json")["qc"], json({{"state", "pending"}}));

  daemon_->start();
  Conn c2(daemon_->socket());
  json w;
  for (int i = 0; i < 1200; ++i) {
    w = c2.ok("capture.wait", {{"take_id", t["take_id"]}, {"timeout_s", 1}});
    if (w["qc"].value("state", "") != "pending") break;
    std::this_thread::sleep_for(milliseconds(100));
  }
  EXPECT_EQ(w["qc"].value("state", ""), "done") << w.dump();
  EXPECT_EQ(w["status"], "complete");
  EXPECT_NE(daemon_->logText().find("reconstruction of an earlier run never ended; queued again"), std::string::npos);
  // The staging directories of the killed reconstruction are gone.
  for (const auto& e : fs::directory_iterator(take / "recon"))
    EXPECT_EQ(e.path().filename().string().find(".tmp-"), std::string::npos) << e.path();
}

TEST(LifecycleStartup, ADeviceThatCannotOpenNamesItsConfigEntryAndNoSocketAppears) {
  const fs::path dir = makeTempDir();
  json rig = readJson(fs::path(POLARIG_SOURCE_DIR) / "config/rig.sim.json");
  std::size_t light = 0;
  for (std::size_t i = 0; i < rig["devices"].size(); ++i)
    if (rig["devices"][i]["kind"] == "light") light = i;
  // A Modbus controller nobody serves: the connection is refused at open.
  rig["devices"][light]["backend"] = "modbus";
  rig["devices"][light]["params"] = {{"address", "127.0.0.1"}, {"port", 9}};
  const fs::path config = dir / "rig.json";
  std::ofstream(config) << rig.dump(2);
  const pid_t pid = Daemon::spawn({POLARIGD_BINARY, "--config", config.string(), "--socket",
                                   (dir / "polarigd.sock").string(), "--storage", (dir / "data").string()},
                                  dir / "polarigd.log");
  bool socket_seen = true;
  EXPECT_EQ(waitExit(pid, 60000, dir / "polarigd.sock", socket_seen), 2);
  EXPECT_FALSE(socket_seen);
  const std::string log = readText(dir / "polarigd.log");
  const std::string where = config.string() + ": devices[" + std::to_string(light) + "] (light " +
                            rig["devices"][light]["id"].get<std::string>() + ", backend modbus) cannot start";
  EXPECT_NE(log.find(where), std::string::npos) << log;
  fs::remove_all(dir);
}

}  // namespace
}  // namespace polarig::simtest
