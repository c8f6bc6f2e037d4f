// The built `polarig` binary against the fake daemon: the params each
// subcommand sends, what it prints, and its exit codes.

#include <fcntl.h>
#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <csignal>
#include <fstream>
#include <sstream>
#include <thread>

#include "fake_server.h"

#ifndef POLARIG_BIN
#error "POLARIG_BIN must name the polarig executable"
#endif

namespace polarig::cli {
namespace {

using nlohmann::json;
using testing::FakeConnection;
using testing::FakeServer;

struct Ran {
  int code = -1;
  std::string out;
  std::string err;
};

std::string slurp(const std::string& path) {
  std::ifstream in(path);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// Runs polarig with `args`; `env` entries are "NAME=value" added to a clean
// environment (no POLARIG_SOCKET leaking in from the developer's shell).
// `during` runs while the child is alive (e.g. to send it SIGINT).
Ran runBinary(const std::vector<std::string>& args, const std::vector<std::string>& env = {},
              const std::function<void(pid_t, const std::string& out_path)>& during = {}) {
  char tmpl[] = "/tmp/polarig-cli-run-XXXXXX";
  if (::mkdtemp(tmpl) == nullptr) return {};
  const std::string dir = tmpl;
  const std::string out_path = dir + "/out", err_path = dir + "/err";
  const pid_t pid = ::fork();
  if (pid == 0) {
    const int out = ::open(out_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0600);
    const int err = ::open(err_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0600);
    ::dup2(out, 1);
    ::dup2(err, 2);
    std::vector<std::string> all = {POLARIG_BIN};
    all.insert(all.end(), args.begin(), args.end());
    std::vector<char*> argv;
    for (auto& a : all) argv.push_back(a.data());
    argv.push_back(nullptr);
    std::vector<std::string> envs = {"PATH=/usr/bin:/bin", "XDG_RUNTIME_DIR=" + dir + "/xdg"};
    envs.insert(envs.end(), env.begin(), env.end());
    std::vector<char*> envp;
    for (auto& e : envs) envp.push_back(e.data());
    envp.push_back(nullptr);
    ::execve(POLARIG_BIN, argv.data(), envp.data());
    ::_exit(127);
  }
  if (during) during(pid, out_path);
  // Never hang the suite on a wedged child: kill it after 30 s.
  int status = 0;
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(30);
  while (::waitpid(pid, &status, WNOHANG) == 0) {
    if (std::chrono::steady_clock::now() > deadline) {
      ::kill(pid, SIGKILL);
      ::waitpid(pid, &status, 0);
      break;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  Ran r;
  r.code = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
  r.out = slurp(out_path);
  r.err = slurp(err_path);
  std::error_code ec;
  std::filesystem::remove_all(dir, ec);
  return r;
}

Ran runAt(const FakeServer& s, std::vector<std::string> args,
          const std::vector<std::string>& env = {}) {
  args.insert(args.begin(), {"--socket", s.path()});
  return runBinary(args, env);
}

json lastParams(const FakeServer& s, const std::string& method) {
  const auto reqs = s.requests();
  for (auto it = reqs.rbegin(); it != reqs.rend(); ++it)
    if ((*it).value("method", "") == method) return (*it)["params"];
  return nullptr;
}

// A take of `shots` shots pushed the way polarigd pushes them.
void pushTake(FakeConnection& c, const std::string& take_id, int shots, const std::string& end) {
  static const char* kPatterns[] = {"x+", "x-", "y+"};
  c.event("take.started", {{"take_id", take_id}, {"expression", "smile"}, {"shots", shots}});
  for (int i = 0; i < shots; ++i)
    c.event("shot.completed",
            {{"take_id", take_id},
             {"shot", i},
             {"pattern", kPatterns[i % 3]},
             {"polarization", i % 2 ? "parallel" : "cross"},
             {"frames", json::array({{{"camera", "cam0"}, {"file", "/d/f.tiff"}}})}});
  c.event("take." + end, {{"take_id", take_id}});
}

TEST(CliCommand, NoDaemonExits3AndNamesTheSocket) {
  const Ran r = runBinary({"--socket", "/tmp/polarig-cli-test-nothing-here.sock", "rig", "status"});
  EXPECT_EQ(r.code, 3);
  EXPECT_NE(r.err.find("/tmp/polarig-cli-test-nothing-here.sock"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("polarigd"), std::string::npos) << r.err;
}

TEST(CliCommand, DefaultSocketComesFromEnvironment) {
  FakeServer s;
  s.reply("rig.status", {{"state", "idle"}});
  const Ran r = runBinary({"rig", "status"}, {"POLARIG_SOCKET=" + s.path()});
  EXPECT_EQ(r.code, 0) << r.err;
  const Ran none = runBinary({"rig", "status"});
  EXPECT_EQ(none.code, 3);
  EXPECT_NE(none.err.find("/xdg/polarig/polarigd.sock"), std::string::npos) << none.err;
}

TEST(CliCommand, UsageErrorsExit2) {
  EXPECT_EQ(runBinary({}).code, 2);
  EXPECT_EQ(runBinary({"rig"}).code, 2);
  EXPECT_EQ(runBinary({"frobnicate"}).code, 2);
  EXPECT_EQ(runBinary({"devices", "set", "cam0"}).code, 2);
  EXPECT_EQ(runBinary({"devices", "set", "pol0", "--state", "diagonal"}).code, 2);
  EXPECT_EQ(runBinary({"devices", "set", "pol0", "--state", "cross", "--pattern", "full"}).code, 2);
  EXPECT_EQ(runBinary({"queue", "add"}).code, 2);
  EXPECT_EQ(runBinary({"queue", "add", "smile", "--prompt", "Smile"}).code, 2);
  EXPECT_EQ(runBinary({"queue", "add", "smile", "--front", "--position", "2"}).code, 2);
  EXPECT_EQ(runBinary({"--timeout", "-1", "rig", "info"}).code, 2);
}

TEST(CliCommand, HelpExits0) {
  const Ran r = runBinary({"--help"});
  EXPECT_EQ(r.code, 0);
  EXPECT_NE(r.out.find("capture"), std::string::npos);
  EXPECT_EQ(runBinary({"queue", "add", "--help"}).code, 0);
}

TEST(CliCommand, RigStatusHumanAndJson) {
  FakeServer s;
  const json status = {
      {"state", "idle"}, {"session", nullptr}, {"take", nullptr}, {"status_uid", "u1"}};
  s.reply("rig.status", status);
  const Ran human = runAt(s, {"rig", "status"});
  EXPECT_EQ(human.code, 0) << human.err;
  EXPECT_NE(human.out.find("state:      idle\n"), std::string::npos) << human.out;
  const Ran js = runAt(s, {"rig", "status", "--json"});  // global flag after the subcommand
  EXPECT_EQ(js.code, 0);
  EXPECT_EQ(json::parse(js.out), status);
  EXPECT_EQ(std::count(js.out.begin(), js.out.end(), '\n'), 1);
}

TEST(CliCommand, DaemonErrorExits1WithMessageAndReason) {
  FakeServer s;
  s.on("session.open", [](const json& req, FakeConnection& c) {
    c.error(req, -32602, "Subject names are 1-64 characters of [A-Za-z0-9._-].", "invalid_name");
  });
  const Ran r = runAt(s, {"session", "open", "bad/name"});
  EXPECT_EQ(r.code, 1);
  EXPECT_EQ(r.err,
            "polarig: Subject names are 1-64 characters of [A-Za-z0-9._-]. (invalid_name)\n");
  EXPECT_EQ(lastParams(s, "session.open"), json({{"subject", "bad/name"}}));
}

TEST(CliCommand, UnknownMethodIsADaemonError) {
  FakeServer s;  // answers rig.info with -32601
  EXPECT_EQ(runAt(s, {"rig", "info"}).code, 1);
}

TEST(CliCommand, SilentDaemonExits4) {
  FakeServer s;
  s.on("rig.info", [](const json&, FakeConnection&) {});
  const auto t0 = std::chrono::steady_clock::now();
  const Ran r = runAt(s, {"--timeout", "0.3", "rig", "info"});
  EXPECT_EQ(r.code, 4) << r.err;
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(5));
  EXPECT_NE(r.err.find("rig.info"), std::string::npos);
}

TEST(CliCommand, DaemonVanishingMidCallExits3) {
  FakeServer s;
  s.on("capture.abort", [](const json&, FakeConnection& c) { c.close(); });
  const Ran r = runAt(s, {"capture", "abort"});
  EXPECT_EQ(r.code, 3);
  EXPECT_NE(r.err.find(s.path()), std::string::npos) << r.err;
}

TEST(CliCommand, EverySubcommandSendsItsMethodAndParams) {
  FakeServer s;
  const std::vector<std::pair<std::vector<std::string>, std::pair<std::string, json>>> cases = {
      {{"rig", "info"}, {"rig.info", json::object()}},
      {{"devices", "list"}, {"devices.list", json::object()}},
      {{"devices", "set", "light0", "--pattern", "x-"},
       {"devices.set", {{"id", "light0"}, {"pattern", "x-"}}}},
      {{"devices", "set", "pol0", "--state", "parallel"},
       {"devices.set", {{"id", "pol0"}, {"state", "parallel"}}}},
      {{"session", "open", "emily", "--operator", "ana", "--notes", "left ear"},
       {"session.open", {{"subject", "emily"}, {"operator", "ana"}, {"notes", "left ear"}}}},
      {{"session", "close"}, {"session.close", json::object()}},
      {{"session", "get"}, {"session.get", json::object()}},
      {{"session", "get", "s1"}, {"session.get", {{"session_id", "s1"}}}},
      {{"session", "list", "--subject", "emily"}, {"session.list", {{"subject", "emily"}}}},
      {{"capture", "start", "smile", "--protocol", "quick3"},
       {"capture.start", {{"expression", "smile"}, {"protocol", "quick3"}}}},
      {{"capture", "wait", "t1", "--timeout", "5"},
       {"capture.wait", {{"take_id", "t1"}, {"timeout_s", 5.0}}}},
      {{"capture", "pause"}, {"capture.pause", {{"mode", "deferred"}}}},
      {{"capture", "pause", "--immediate"}, {"capture.pause", {{"mode", "immediate"}}}},
      {{"capture", "resume"}, {"capture.resume", json::object()}},
      {{"capture", "abort"}, {"capture.abort", json::object()}},
      {{"queue", "add", "neutral", "smile"},
       {"queue.add", {{"items", {{{"expression", "neutral"}}, {{"expression", "smile"}}}}}}},
      {{"queue", "add", "smile", "--protocol", "full15", "--hold", "--prompt", "Big smile",
        "--front"},
       {"queue.add",
        {{"items",
          {{{"expression", "smile"},
            {"protocol", "full15"},
            {"hold", true},
            {"prompt", "Big smile"}}}},
         {"position", "front"}}}},
      {{"queue", "add", "blink", "--position", "2"},
       {"queue.add", {{"items", {{{"expression", "blink"}}}}, {"position", 2}}}},
      {{"queue", "list"}, {"queue.list", json::object()}},
      {{"queue", "remove", "q7"}, {"queue.remove", {{"item_id", "q7"}}}},
      {{"queue", "clear"}, {"queue.clear", json::object()}},
      {{"queue", "start"}, {"queue.start", json::object()}},
      {{"queue", "continue"}, {"queue.continue", json::object()}},
      {{"queue", "stop"}, {"queue.stop", json::object()}},
      {{"lock", "acquire", "console-1"}, {"lock.acquire", {{"owner", "console-1"}}}},
      {{"lock", "release", "K42"}, {"lock.release", {{"lock_key", "K42"}}}},
      {{"sim", "fault", "cam0", "drop_frame", "--count", "3"},
       {"sim.fault", {{"device", "cam0"}, {"fault", "drop_frame"}, {"count", 3}}}},
      {{"sim", "fault", "pol0", "stuck"}, {"sim.fault", {{"device", "pol0"}, {"fault", "stuck"}}}},
  };
  for (const auto& [args, expect] : cases) {
    const auto& [method, params] = expect;
    json result = json::object();
    if (method == "capture.wait")
      result = {{"take_id", "t1"}, {"status", "complete"}, {"path", "/d/t1"}, {"shots", 3}};
    s.reply(method, result);
    const Ran r = runAt(s, args);
    std::string joined;
    for (const auto& a : args) joined += a + " ";
    EXPECT_EQ(r.code, 0) << joined << r.err;
    EXPECT_EQ(lastParams(s, method), params) << joined;
  }
}

TEST(CliCommand, QueueAddFromFile) {
  FakeServer s;
  s.reply("queue.add", {{"items", {{{"item_id", "q1"}, {"expression", "neutral"}}}}});
  const std::string file = s.dir() + "/items.json";
  std::ofstream(file)
      << R"([{"expression":"neutral"},{"expression":"smile","hold":true,"prompt":"Smile"}])";
  const Ran r = runAt(s, {"queue", "add", "--file", file, "--front"});
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_EQ(lastParams(s, "queue.add"),
            json({{"items",
                   {{{"expression", "neutral"}},
                    {{"expression", "smile"}, {"hold", true}, {"prompt", "Smile"}}}},
                  {"position", "front"}}));
  EXPECT_NE(r.out.find("q1"), std::string::npos) << r.out;
  EXPECT_EQ(runAt(s, {"queue", "add", "--file", file, "smile"}).code, 2);
}

TEST(CliCommand, QueueRemoveRetriesANumericId) {
  FakeServer s;
  s.on("queue.remove", [](const json& req, FakeConnection& c) {
    if (!req["params"]["item_id"].is_number_integer())
      c.error(req, -32602, "item_id must be an integer.", "wrong_type");
    else
      c.result(req, json::object());
  });
  const Ran r = runAt(s, {"queue", "remove", "7"});
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_EQ(lastParams(s, "queue.remove"), json({{"item_id", 7}}));
}

TEST(CliCommand, LockKeyGoesWithEveryCall) {
  FakeServer s;
  s.reply("capture.abort", json::object());
  s.reply("lock.release", json::object());
  EXPECT_EQ(runAt(s, {"--lock-key", "K1", "capture", "abort"}).code, 0);
  EXPECT_EQ(lastParams(s, "capture.abort"), json({{"lock_key", "K1"}}));
  EXPECT_EQ(runAt(s, {"capture", "abort"}, {"POLARIG_LOCK_KEY=K2"}).code, 0);
  EXPECT_EQ(lastParams(s, "capture.abort"), json({{"lock_key", "K2"}}));
  // lock release names the key it releases, whatever the global one is.
  EXPECT_EQ(runAt(s, {"--lock-key", "K1", "lock", "release", "K9"}).code, 0);
  EXPECT_EQ(lastParams(s, "lock.release"), json({{"lock_key", "K9"}}));
}

TEST(CliCommand, LockAcquirePrintsTheKey) {
  FakeServer s;
  s.reply("lock.acquire", {{"lock_key", "abc123"}});
  const Ran r = runAt(s, {"lock", "acquire", "console-1"});
  EXPECT_EQ(r.code, 0);
  EXPECT_EQ(r.out, "lock_key: abc123\n");
  EXPECT_NE(r.err.find("POLARIG_LOCK_KEY"), std::string::npos);
}

TEST(CliCommand, DevicesAndSessionsAreTables) {
  FakeServer s;
  s.reply(
      "devices.list",
      {{"devices", {{{"id", "cam0"}, {"kind", "camera"}, {"backend", "sim"}, {"state", "ok"}}}}});
  s.reply("session.list", {{"sessions",
                            {{{"session_id", "s1"},
                              {"subject", "emily"},
                              {"path", "/d"},
                              {"takes", 1},
                              {"closed", false}}}}});
  const Ran d = runAt(s, {"devices", "list"});
  EXPECT_EQ(d.out, "ID    KIND    BACKEND  STATE\ncam0  camera  sim      ok\n");
  const Ran l = runAt(s, {"session", "list"});
  EXPECT_EQ(l.out,
            "SESSION_ID  SUBJECT  TAKES  CLOSED  PATH\ns1          emily    1      no      /d\n");
}

TEST(CliCommand, CaptureWaitOutcomes) {
  FakeServer s;
  s.on("capture.wait", [](const json& req, FakeConnection& c) {
    const std::string id = req["params"]["take_id"];
    if (id == "t-done")
      c.result(req, {{"take_id", id}, {"status", "complete"}, {"path", "/d/t"}, {"shots", 15}});
    else if (id == "t-fail")
      c.result(req, {{"take_id", id},
                     {"status", "failed"},
                     {"path", "/d/t"},
                     {"shots", 4},
                     {"error",
                      {{"message", "Polarizer pol0 never reached position."},
                       {"reason", "not_in_position"}}}});
    else
      c.error(req, -32001, "The take has not ended yet.", "timeout");
  });
  const Ran done = runAt(s, {"capture", "wait", "t-done"});
  EXPECT_EQ(done.code, 0) << done.err;
  EXPECT_NE(done.out.find("status:  complete"), std::string::npos) << done.out;
  const Ran fail = runAt(s, {"capture", "wait", "t-fail"});
  EXPECT_EQ(fail.code, 1);
  EXPECT_NE(fail.err.find("failed: Polarizer pol0 never reached position. (not_in_position)"),
            std::string::npos)
      << fail.err;
  const Ran slow = runAt(s, {"capture", "wait", "t-slow", "--timeout", "1"});
  EXPECT_EQ(slow.code, 4);
  EXPECT_EQ(lastParams(s, "capture.wait")["timeout_s"], 1.0);
}

// The daemon side of `capture start --wait`: accepts the take, pushes its
// events, answers capture.wait with `status`.
void serveTake(FakeServer& s, const std::string& end, const std::string& status,
               bool retake = false) {
  s.on("capture.start", [end](const json& req, FakeConnection& c) {
    c.result(req, {{"take_id", "t7"}});
    c.event("take.started",
            {{"take_id", "t-other"}, {"shots", 99}});  // someone else's take: ignored
    pushTake(c, "t7", 3, end);
  });
  s.on("capture.wait", [status, retake](const json& req, FakeConnection& c) {
    if (retake)
      c.event("reconstruction.completed",
              {{"take_id", "t7"},
               {"outputs", json::object()},
               {"metrics", {{"retake_advised", true}, {"reason", "subject moved"}}}});
    c.result(req, {{"take_id", "t7"},
                   {"status", status},
                   {"path", "/d/s1/takes/007-smile"},
                   {"shots", 3},
                   {"reason", status == "complete" ? "" : "operator abort"}});
  });
}

TEST(CliCommand, CaptureStartWaitFollowsShots) {
  FakeServer s;
  serveTake(s, "completed", "complete");
  const Ran r = runAt(s, {"capture", "start", "smile", "--wait"});
  EXPECT_EQ(r.code, 0) << r.err;
  const std::vector<std::string> order = s.methods();
  ASSERT_GE(order.size(), 3u);
  EXPECT_EQ(order[0], "events.subscribe");
  EXPECT_EQ(order[1], "capture.start");
  EXPECT_EQ(order.back(), "capture.wait");
  EXPECT_EQ(lastParams(s, "events.subscribe"),
            json({{"topics", {"take.", "shot.", "reconstruction."}}}));
  EXPECT_EQ(lastParams(s, "capture.wait")["take_id"], "t7");
  // stderr is not a TTY here: one plain line per shot.
  EXPECT_NE(r.err.find("shot 1/3 x+ cross\nshot 2/3 x- parallel\nshot 3/3 y+ cross\n"),
            std::string::npos)
      << r.err;
  EXPECT_EQ(r.err.find("99"), std::string::npos) << r.err;
  EXPECT_NE(r.out.find("status:  complete"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("path:    /d/s1/takes/007-smile"), std::string::npos) << r.out;
}

TEST(CliCommand, CaptureStartWaitUsesDaemonCountsAndShowsFailedShots) {
  // polarigd's own shape: the accept result and shot.completed carry the
  // shot count and shots_done; a failed shot is re-shot.
  FakeServer s;
  s.on("capture.start", [](const json& req, FakeConnection& c) {
    c.result(req, {{"take_id", "t5"}, {"shots", 2}});
    c.event("shot.completed", {{"take_id", "t5"},
                               {"shot", 0},
                               {"shots_done", 1},
                               {"shots", 2},
                               {"pattern", "x+"},
                               {"polarization", "cross"}});
    c.event("shot.failed", {{"take_id", "t5"},
                            {"shot", 1},
                            {"attempt", 0},
                            {"reason", "timeout"},
                            {"message", "Camera cam1 sent no frame in time."}});
    c.event("shot.completed", {{"take_id", "t5"},
                               {"shot", 1},
                               {"shots_done", 2},
                               {"shots", 2},
                               {"pattern", "x-"},
                               {"polarization", "cross"}});
    c.event("take.completed", {{"take_id", "t5"}});
  });
  s.reply("capture.wait",
          {{"take_id", "t5"}, {"status", "complete"}, {"path", "/d"}, {"shots", 2}});
  const Ran r = runAt(s, {"capture", "start", "smile", "--wait"});
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.err.find("shot 1/2 x+ cross\npolarig: shot 1 failed (attempt 0): Camera cam1 sent no "
                       "frame in time.\n"
                       "shot 2/2 x- cross\n"),
            std::string::npos)
      << r.err;
}

TEST(CliCommand, CaptureStartWaitJsonPrintsOneOutcomeLine) {
  FakeServer s;
  serveTake(s, "completed", "complete");
  const Ran r = runAt(s, {"--json", "capture", "start", "smile", "--wait"});
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_EQ(json::parse(r.out)["status"], "complete");
}

TEST(CliCommand, CaptureStartWaitAbortedExits1WithReason) {
  FakeServer s;
  serveTake(s, "aborted", "aborted");
  const Ran r = runAt(s, {"capture", "start", "smile", "--wait"});
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find("take t7 aborted: operator abort"), std::string::npos) << r.err;
}

TEST(CliCommand, CaptureStartWaitReportsRetakeAdvice) {
  FakeServer s;
  serveTake(s, "completed", "complete", /*retake=*/true);
  const Ran r = runAt(s, {"capture", "start", "smile", "--wait"});
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.out.find("advice: retake advised: subject moved"), std::string::npos) << r.out;
}

// polarigd's shape: the take ends with qc "pending", the reconstruction's
// verdict comes later as an event, and capture.wait then answers with it.
TEST(CliCommand, CaptureStartWaitWaitsForThePendingReconstruction) {
  FakeServer s;
  s.on("capture.start", [](const json& req, FakeConnection& c) {
    c.result(req, {{"take_id", "t7"}});
    pushTake(c, "t7", 1, "completed");
  });
  auto asked = std::make_shared<int>(0);
  s.on("capture.wait", [asked](const json& req, FakeConnection& c) {
    const bool first = (*asked)++ == 0;
    const json qc = first ? json{{"state", "pending"}}
                          : json{{"state", "done"}, {"retake_advised", true}, {"reasons", {"cam0: motion score 0.05"}}};
    c.result(req, {{"take_id", "t7"}, {"status", "complete"}, {"path", "/d/t7"}, {"shots", 1}, {"qc", qc}});
    if (first)
      c.event("reconstruction.completed",
              {{"take_id", "t7"}, {"seconds", 1.25}, {"metrics", {{"retake_advised", true}}}});
  });
  const Ran r = runAt(s, {"capture", "start", "smile", "--wait"});
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.err.find("polarig: reconstructed in 1.2 s: maps in /d/t7/recon/"), std::string::npos) << r.err;
  EXPECT_EQ(*asked, 2);
  EXPECT_NE(r.out.find("advice: retake advised: cam0: motion score 0.05"), std::string::npos) << r.out;
}

TEST(CliCommand, CaptureStartWaitGivesUpOnASlowReconstruction) {
  FakeServer s;
  s.on("capture.start", [](const json& req, FakeConnection& c) {
    c.result(req, {{"take_id", "t7"}});
    pushTake(c, "t7", 1, "completed");
  });
  s.reply("capture.wait", {{"take_id", "t7"}, {"status", "complete"}, {"path", "/d/t7"}, {"shots", 1},
                           {"qc", {{"state", "pending"}}}});
  const Ran r = runAt(s, {"capture", "start", "smile", "--wait", "--recon-wait", "0.5"});
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.err.find("reconstruction of take t7 not finished after 0.5 s"), std::string::npos) << r.err;
}

TEST(CliCommand, CaptureStartWaitNoticesALostTerminalEvent) {
  // take.completed never arrives (dropped); rig.status shows no take, so the
  // client asks capture.wait instead of waiting out its deadline.
  FakeServer s;
  s.on("capture.start", [](const json& req, FakeConnection& c) {
    c.result(req, {{"take_id", "t8"}});
    c.event("take.started", {{"take_id", "t8"}, {"shots", 1}});
  });
  s.reply("rig.status", {{"state", "idle"}, {"take", nullptr}});
  s.reply("capture.wait",
          {{"take_id", "t8"}, {"status", "complete"}, {"path", "/d"}, {"shots", 1}});
  const auto t0 = std::chrono::steady_clock::now();
  const Ran r = runAt(s, {"capture", "start", "smile", "--wait"});
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(10));
}

TEST(CliCommand, CaptureStartRefusedExits1) {
  FakeServer s;
  s.on("capture.start", [](const json& req, FakeConnection& c) {
    c.error(req, -32001, "No session is open; open one with session open.", "no_session");
  });
  const Ran r = runAt(s, {"capture", "start", "smile", "--wait"});
  EXPECT_EQ(r.code, 1);
  EXPECT_EQ(r.err, "polarig: No session is open; open one with session open. (no_session)\n");
}

TEST(CliCommand, EventsPrintsOneLinePerEventUntilTheDaemonGoes) {
  FakeServer s;
  s.on("events.subscribe", [](const json& req, FakeConnection& c) {
    c.result(req, {{"subscribed", req["params"].value("topics", json::array())}});
    c.event("device.fault", {{"device", "cam0"}, {"reason", "timeout"}});
    c.event("queue.holding", {{"prompt", "Big smile, eyes open"}});
    c.close();
  });
  const Ran r = runAt(s, {"events", "--topic", "device.", "--topic", "queue."});
  EXPECT_EQ(r.code, 3);
  EXPECT_EQ(lastParams(s, "events.subscribe"), json({{"topics", {"device.", "queue."}}}));
  EXPECT_EQ(std::count(r.out.begin(), r.out.end(), '\n'), 2) << r.out;
  EXPECT_NE(r.out.find(" #1 device.fault device=cam0 reason=timeout\n"), std::string::npos)
      << r.out;
  EXPECT_NE(r.out.find("prompt=\"Big smile, eyes open\""), std::string::npos) << r.out;

  const Ran js = runAt(s, {"--json", "events"});
  EXPECT_EQ(lastParams(s, "events.subscribe"), json::object());
  std::istringstream lines(js.out);
  std::string first;
  std::getline(lines, first);
  EXPECT_EQ(json::parse(first)["type"], "device.fault");
}

TEST(CliCommand, EventsEndsCleanlyOnCtrlC) {
  FakeServer s;
  s.on("events.subscribe", [](const json& req, FakeConnection& c) {
    c.result(req, {{"subscribed", json::array()}});
    c.event("state.changed", {{"state", "idle"}});
  });
  const Ran r =
      runBinary({"--socket", s.path(), "events"}, {}, [](pid_t pid, const std::string& out_path) {
        const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(10);
        while (slurp(out_path).find("state.changed") == std::string::npos &&
               std::chrono::steady_clock::now() < deadline)
          std::this_thread::sleep_for(std::chrono::milliseconds(10));
        ::kill(pid, SIGINT);
      });
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.out.find("state.changed state=idle"), std::string::npos);
}

TEST(CliCommand, CaptureWaitCtrlCExits130AndSaysTheTakeGoesOn) {
  FakeServer s;
  s.on("capture.start", [](const json& req, FakeConnection& c) {
    c.result(req, {{"take_id", "t9"}});
    c.event("take.started", {{"take_id", "t9"}, {"shots", 15}});
  });
  s.reply("rig.status",
          {{"state", "capturing"}, {"take", {{"take_id", "t9"}, {"shot", 0}, {"shots", 15}}}});
  const Ran r = runBinary({"--socket", s.path(), "capture", "start", "smile", "--wait"}, {},
                          [&s](pid_t pid, const std::string&) {
                            s.waitForRequests(2, std::chrono::seconds(10));
                            std::this_thread::sleep_for(std::chrono::milliseconds(200));
                            ::kill(pid, SIGINT);
                          });
  EXPECT_EQ(r.code, 130) << r.err;
  EXPECT_NE(r.err.find("polarig capture wait t9"), std::string::npos) << r.err;
}

}  // namespace
}  // namespace polarig::cli
