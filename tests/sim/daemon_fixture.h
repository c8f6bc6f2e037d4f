// Runs the real polarigd binary on the embedded simulated rig in a fresh
// temporary directory, and talks to it over its Unix socket like any client.
#pragma once

#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <functional>
#include <string>
#include <thread>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/cli/client.h"

namespace polarig::simtest {

namespace fs = std::filesystem;
using nlohmann::json;
using std::chrono::milliseconds;

inline fs::path makeTempDir() {
  char tmpl[] = "/tmp/polarig-simtest.XXXXXX";
  char* d = ::mkdtemp(tmpl);
  if (!d) throw std::runtime_error("mkdtemp failed");
  return d;
}

inline json readJson(const fs::path& p) {
  std::ifstream in(p);
  return json::parse(in);
}

class Daemon {
 public:
  explicit Daemon(fs::path dir) : dir_(std::move(dir)) {}
  ~Daemon() { stop(); }

  fs::path socket() const { return dir_ / "polarigd.sock"; }
  fs::path storage() const { return dir_ / "data"; }
  fs::path log() const { return dir_ / "polarigd.log"; }

  // A command polarigd runs under (e.g. unshare into a network namespace):
  // the launcher gets polarigd's path and arguments after its own.
  void setLauncher(std::vector<std::string> launcher) { launcher_ = std::move(launcher); }

  // Starts polarigd; returns once its socket answers (or fails the test
  // after `startup_s`: the sim face's ray cast at camera open takes a minute
  // on a loaded machine).
  void start(const std::vector<std::string>& extra = {}, int startup_s = 10) {
    std::vector<std::string> args = launcher_;
    for (const std::string& a : {std::string(POLARIGD_BINARY), std::string("--socket"), socket().string(),
                                 std::string("--storage"), storage().string(), std::string("--log-level"),
                                 std::string("debug")})
      args.push_back(a);
    args.insert(args.end(), extra.begin(), extra.end());
    pid_ = spawn(args, log());
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(startup_s);
    while (std::chrono::steady_clock::now() < deadline) {
      cli::Client c;
      if (c.connect(socket().string(), milliseconds(100)).ok()) return;
      int status = 0;
      if (::waitpid(pid_, &status, WNOHANG) == pid_) {
        pid_ = -1;
        FAIL() << "polarigd exited during start-up; log:\n" << logText();
      }
      std::this_thread::sleep_for(milliseconds(25));
    }
    FAIL() << "polarigd did not open its socket; log:\n" << logText();
  }

  // SIGTERM and wait; returns the exit status (or -1 if it had to be killed).
  int stop(int sig = SIGTERM) {
    if (pid_ <= 0) return exit_status_;
    ::kill(pid_, sig);
    int status = 0;
    for (int i = 0; i < 600; ++i) {
      if (::waitpid(pid_, &status, WNOHANG) == pid_) {
        pid_ = -1;
        exit_status_ = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
        return exit_status_;
      }
      std::this_thread::sleep_for(milliseconds(25));
    }
    ::kill(pid_, SIGKILL);
    ::waitpid(pid_, &status, 0);
    pid_ = -1;
    exit_status_ = -1;
    return exit_status_;
  }

  bool alive() const { return pid_ > 0 && ::kill(pid_, 0) == 0; }
  pid_t pid() const { return pid_; }
  std::string logText() const {
    std::ifstream in(log());
    return std::string(std::istreambuf_iterator<char>(in), {});
  }

  static pid_t spawn(const std::vector<std::string>& args, const fs::path& log) {
    const pid_t pid = ::fork();
    if (pid == 0) {
      const int fd = ::open(log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
      if (fd >= 0) {
        ::dup2(fd, 2);
        ::dup2(fd, 1);
      }
      std::vector<char*> argv;
      for (const auto& a : args) argv.push_back(const_cast<char*>(a.c_str()));
      argv.push_back(nullptr);
      ::execv(argv[0], argv.data());
      _exit(127);
    }
    return pid;
  }

 private:
  std::vector<std::string> launcher_;
  fs::path dir_;
  pid_t pid_ = -1;
  int exit_status_ = 0;
};

// A connected client whose calls fail the test on transport errors.
class Conn {
 public:
  explicit Conn(const fs::path& socket) {
    auto r = client_.connect(socket.string(), milliseconds(2000));
    EXPECT_TRUE(r.ok()) << r.detail;
  }
  // The result of a call that must succeed.
  json ok(const std::string& method, const json& params = json::object(), int timeout_ms = 10000) {
    auto r = client_.call(method, params, milliseconds(timeout_ms));
    EXPECT_EQ(r.status, cli::ClientStatus::kOk)
        << method << " " << params.dump() << " -> " << r.error.code << " " << r.error.message << " " << r.detail;
    return r.result;
  }
  // The error of a call that must fail: {code, message, data}.
  json err(const std::string& method, const json& params = json::object(), int timeout_ms = 10000) {
    auto r = client_.call(method, params, milliseconds(timeout_ms));
    EXPECT_EQ(r.status, cli::ClientStatus::kRpcError) << method << " unexpectedly " << cli::toString(r.status)
                                                      << " " << r.result.dump();
    return {{"code", r.error.code}, {"message", r.error.message}, {"data", r.error.data}};
  }
  cli::CallResult call(const std::string& method, const json& params, int timeout_ms = 10000) {
    return client_.call(method, params, milliseconds(timeout_ms));
  }
  // Waits for an event of `type` (and matching `pred`), up to timeout.
  json waitEvent(const std::string& type, int timeout_ms = 10000,
                 const std::function<bool(const json&)>& pred = nullptr) {
    const auto deadline = std::chrono::steady_clock::now() + milliseconds(timeout_ms);
    while (std::chrono::steady_clock::now() < deadline) {
      auto left = std::chrono::duration_cast<milliseconds>(deadline - std::chrono::steady_clock::now());
      auto e = client_.nextEvent(left);
      if (!e.ok()) break;
      seen_.push_back(e.params);
      if (e.params.value("type", "") == type && (!pred || pred(e.params))) return e.params;
    }
    ADD_FAILURE() << "no event " << type << " within " << timeout_ms << " ms";
    return nullptr;
  }
  const std::vector<json>& seen() const { return seen_; }
  cli::Client& client() { return client_; }

 private:
  cli::Client client_;
  std::vector<json> seen_;
};

// A raw socket for malformed input: bytes in, lines out.
class RawConn {
 public:
  explicit RawConn(const fs::path& socket) {
    fd_ = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
    sockaddr_un addr{};
    addr.sun_family = AF_UNIX;
    std::snprintf(addr.sun_path, sizeof addr.sun_path, "%s", socket.c_str());
    if (::connect(fd_, reinterpret_cast<sockaddr*>(&addr), sizeof addr) != 0) {
      ADD_FAILURE() << "raw connect failed";
    }
    timeval tv{5, 0};
    ::setsockopt(fd_, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
  }
  ~RawConn() { close(); }
  void close() {
    if (fd_ >= 0) ::close(fd_);
    fd_ = -1;
  }
  bool send(const std::string& bytes) {
    std::size_t off = 0;
    while (off < bytes.size()) {
      const ssize_t n = ::send(fd_, bytes.data() + off, bytes.size() - off, MSG_NOSIGNAL);
      if (n <= 0) return false;
      off += static_cast<std::size_t>(n);
    }
    return true;
  }
  // One line (without '\n'), or "" on timeout/close.
  std::string line() {
    while (true) {
      auto pos = buf_.find('\n');
      if (pos != std::string::npos) {
        std::string l = buf_.substr(0, pos);
        buf_.erase(0, pos + 1);
        return l;
      }
      char tmp[65536];
      const ssize_t n = ::recv(fd_, tmp, sizeof tmp, 0);
      if (n <= 0) return "";
      buf_.append(tmp, static_cast<std::size_t>(n));
    }
  }
  json response() {
    const std::string l = line();
    if (l.empty()) return nullptr;
    return json::parse(l, nullptr, false);
  }
  // True once the daemon has closed this connection.
  // (Linux reports a close with our input unread as a reset, not an EOF.)
  bool closedByPeer() {
    char c;
    const ssize_t n = ::recv(fd_, &c, 1, 0);
    return n == 0 || (n < 0 && errno == ECONNRESET);
  }

 private:
  int fd_ = -1;
  std::string buf_;
};

// Lists every path under `dir` (recursively), relative to it.
inline std::vector<std::string> listTree(const fs::path& dir) {
  std::vector<std::string> out;
  if (!fs::exists(dir)) return out;
  for (const auto& e : fs::recursive_directory_iterator(dir)) out.push_back(fs::relative(e.path(), dir).string());
  return out;
}

// One fresh daemon per test. After the test it must still answer, stop cleanly
// on SIGTERM, and have written nothing outside its storage root.
class DaemonTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = makeTempDir();
    daemon_ = std::make_unique<Daemon>(dir_);
    daemon_->start();
  }
  void TearDown() override {
    if (daemon_->alive()) {
      Conn c(daemon_->socket());
      c.ok("rig.status");
    }
    EXPECT_EQ(daemon_->stop(), 0) << daemon_->logText();
    for (const auto& p : listTree(dir_)) {
      const bool ok = p.rfind("data", 0) == 0 || p == "polarigd.log" || p == "polarigd.sock";
      EXPECT_TRUE(ok) << "unexpected file outside the storage root: " << p;
    }
    fs::remove_all(dir_);
  }
  fs::path dir_;
  std::unique_ptr<Daemon> daemon_;
};

}  // namespace polarig::simtest
