// The JSON-RPC server through a real Unix socket in a temp dir, driven by a
// raw POSIX client so that framing is tested byte for byte.
#include <poll.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <mutex>
#include <optional>
#include <regex>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "polarig/protocol/server.h"

namespace polarig::protocol {
namespace {

using json = nlohmann::json;
using namespace std::chrono_literals;

template <typename F>
bool waitFor(F&& ready, std::chrono::milliseconds timeout = 5s) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (!ready()) {
    if (std::chrono::steady_clock::now() > deadline) return false;
    std::this_thread::sleep_for(1ms);
  }
  return true;
}

// A blocking client on a raw socket, reading line by line with timeouts.
// Thread-bound.
class Client {
 public:
  explicit Client(const std::string& path) {
    fd_ = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
    sockaddr_un addr{};
    addr.sun_family = AF_UNIX;
    std::strncpy(addr.sun_path, path.c_str(), sizeof(addr.sun_path) - 1);
    if (::connect(fd_, reinterpret_cast<const sockaddr*>(&addr), sizeof addr) != 0) {
      ::close(fd_);
      fd_ = -1;
    }
  }
  ~Client() { closeNow(); }
  Client(const Client&) = delete;
  Client& operator=(const Client&) = delete;

  bool connected() const { return fd_ >= 0; }
  void closeNow() {
    if (fd_ >= 0) ::close(fd_);
    fd_ = -1;
  }

  // False once the peer is gone (EPIPE never raises SIGPIPE here).
  bool send(std::string_view bytes) {
    while (!bytes.empty()) {
      const ssize_t n = ::send(fd_, bytes.data(), bytes.size(), MSG_NOSIGNAL);
      if (n < 0) {
        if (errno == EINTR) continue;
        return false;
      }
      bytes.remove_prefix(static_cast<std::size_t>(n));
    }
    return true;
  }
  bool sendJson(const json& j) { return send(j.dump() + "\n"); }

  // nullopt on timeout, EOF or reset (see closed()).
  std::optional<std::string> readLine(std::chrono::milliseconds timeout = 5s) {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      if (auto nl = buf_.find('\n'); nl != std::string::npos) {
        std::string line = buf_.substr(0, nl);
        buf_.erase(0, nl + 1);
        return line;
      }
      if (eof_) return std::nullopt;
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
          deadline - std::chrono::steady_clock::now());
      if (left.count() <= 0) return std::nullopt;
      pollfd p{fd_, POLLIN, 0};
      if (::poll(&p, 1, static_cast<int>(left.count())) <= 0) continue;
      char chunk[65536];
      const ssize_t n = ::recv(fd_, chunk, sizeof chunk, 0);
      if (n <= 0) {
        if (n < 0 && errno == EINTR) continue;
        eof_ = true;  // EOF, or ECONNRESET when the server closed with unread input
        continue;
      }
      buf_.append(chunk, static_cast<std::size_t>(n));
    }
  }
  std::optional<json> readJson(std::chrono::milliseconds timeout = 5s) {
    auto line = readLine(timeout);
    if (!line) return std::nullopt;
    return json::parse(*line);
  }
  json call(const json& request) {
    EXPECT_TRUE(sendJson(request));
    auto r = readJson();
    EXPECT_TRUE(r.has_value()) << "no answer to " << request.dump();
    return r.value_or(json());
  }
  // Reads and discards until the server closes the connection.
  bool waitClosed(std::chrono::milliseconds timeout = 5s) {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    while (!eof_ && std::chrono::steady_clock::now() < deadline) {
      readLine(10ms);
      buf_.clear();
    }
    return eof_;
  }
  bool closed() const { return eof_; }

 private:
  int fd_ = -1;
  std::string buf_;
  bool eof_ = false;
};

json request(const json& id, const std::string& method, const json& params = json::object()) {
  return {{"jsonrpc", "2.0"}, {"id", id}, {"method", method}, {"params", params}};
}
json notification(const std::string& method, const json& params = json::object()) {
  return {{"jsonrpc", "2.0"}, {"method", method}, {"params", params}};
}

class ServerTest : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/polarig-proto-XXXXXX";
    ASSERT_NE(::mkdtemp(tmpl), nullptr);
    dir_ = tmpl;
    options_.socket_path = dir_ + "/run/polarigd.sock";  // parent does not exist yet
  }
  void TearDown() override {
    if (server_) server_->stop();
    {
      std::lock_guard lock(threads_mutex_);
      for (auto& t : threads_) t.join();
      threads_.clear();
    }
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  // Runs work on its own thread, joined at teardown (for asynchronous replies).
  void spawn(std::function<void()> work) {
    std::lock_guard lock(threads_mutex_);
    threads_.emplace_back(std::move(work));
  }

  void startServer() {
    server_ = std::make_unique<Server>(options_);
    server_->addMethod("echo", [](Call& c) { c.reply->result(c.params); }, false);
    server_->addMethod("whoami", [](Call& c) { c.reply->result({{"connection", c.connection}}); },
                       false);
    server_->addMethod("count", [this](Call& c) {
      ++counted_;
      c.reply->result(json::object());
    }, false);
    server_->addMethod("async", [this](Call& c) {
      auto reply = c.reply;
      json params = c.params;
      spawn([reply, params] {
        std::this_thread::sleep_for(std::chrono::milliseconds(params.value("delay_ms", 20)));
        reply->result({{"echo", params}});
      });
    }, false);
    server_->addMethod("async_big", [this](Call& c) {
      auto reply = c.reply;
      const std::size_t n = c.params.value("n", 0);
      spawn([reply, n] {
        std::this_thread::sleep_for(20ms);
        reply->result({{"data", std::string(n, 'x')}});
      });
    }, false);
    server_->addMethod("big", [](Call& c) {
      c.reply->result({{"data", std::string(c.params.value("n", 0), 'x')}});
    }, false);
    server_->addMethod("drop", [](Call&) {}, false);
    server_->addMethod("stash", [this](Call& c) {
      std::lock_guard lock(stash_mutex_);
      stashed_ = c.reply;
    }, false);
    server_->addMethod("fail", [](Call& c) {
      c.reply->error(paramError("x", "missing", "x is required."));
    }, false);
    server_->addMethod("throw", [](Call&) -> void { throw std::runtime_error("boom"); }, false);
    server_->addMethod("twice", [](Call& c) {
      c.reply->result({{"n", 1}});
      c.reply->result({{"n", 2}});
    }, false);
    server_->addMethod("mutate", [](Call& c) { c.reply->result({{"done", true}}); }, true);
    server_->setLockCheck([this](const json& params) -> std::optional<Error> {
      ++lock_checks_;
      if (params.value("lock_key", "") == "k") return std::nullopt;
      return makeError(ErrorCode::Locked, "locked", "The rig is locked by console-1.");
    });
    server_->onDisconnect([this](std::uint64_t id) {
      std::lock_guard lock(disconnected_mutex_);
      disconnected_.push_back(id);
    });
    auto st = server_->listen();
    ASSERT_TRUE(st.ok()) << st.error().message;
    server_->start();
  }

  std::unique_ptr<Client> connect() {
    auto c = std::make_unique<Client>(options_.socket_path);
    EXPECT_TRUE(c->connected());
    return c;
  }

  std::string dir_;
  ServerOptions options_;
  std::unique_ptr<Server> server_;
  std::atomic<int> counted_{0};
  std::atomic<int> lock_checks_{0};
  std::mutex threads_mutex_;
  std::vector<std::thread> threads_;
  std::mutex disconnected_mutex_;
  std::vector<std::uint64_t> disconnected_;
  std::mutex stash_mutex_;
  std::shared_ptr<Reply> stashed_;
};

void expectError(const json& r, int code, const std::string& reason, const json& id = nullptr) {
  ASSERT_TRUE(r.is_object()) << r.dump();
  EXPECT_EQ(r["jsonrpc"], "2.0") << r.dump();
  EXPECT_EQ(r["id"], id) << r.dump();
  ASSERT_TRUE(r.contains("error")) << r.dump();
  EXPECT_FALSE(r.contains("result")) << r.dump();
  EXPECT_EQ(r["error"]["code"], code) << r.dump();
  EXPECT_EQ(r["error"]["data"]["reason"], reason) << r.dump();
  EXPECT_TRUE(r["error"]["message"].is_string()) << r.dump();
}

// ---- socket life ------------------------------------------------------------

TEST_F(ServerTest, SocketIsCreatedWithMode0660AndRemovedOnStop) {
  startServer();
  struct stat st {};
  ASSERT_EQ(::stat(options_.socket_path.c_str(), &st), 0);
  EXPECT_TRUE(S_ISSOCK(st.st_mode));
  EXPECT_EQ(st.st_mode & 0777, 0660u);
  EXPECT_EQ(server_->socketPath(), options_.socket_path);
  server_->stop();
  EXPECT_FALSE(std::filesystem::exists(options_.socket_path));
  server_->stop();  // idempotent
}

TEST_F(ServerTest, SecondServerOnLiveSocketIsRefused) {
  startServer();
  Server second(options_);
  auto st = second.listen();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().code, ErrorCode::NotAllowed);
  EXPECT_EQ(st.error().reason, "socket_in_use");
  EXPECT_NE(st.error().message.find(options_.socket_path), std::string::npos);
  second.stop();
  // The first one is untouched: file still there, still answering.
  auto c = connect();
  EXPECT_EQ(c->call(request(1, "echo", {{"a", 1}}))["result"]["a"], 1);
}

TEST_F(ServerTest, StaleSocketIsReplaced) {
  std::filesystem::create_directories(dir_ + "/run");
  // bind() then close() leaves a socket file nobody listens on.
  const int fd = ::socket(AF_UNIX, SOCK_STREAM, 0);
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  std::strncpy(addr.sun_path, options_.socket_path.c_str(), sizeof(addr.sun_path) - 1);
  ASSERT_EQ(::bind(fd, reinterpret_cast<const sockaddr*>(&addr), sizeof addr), 0);
  ::close(fd);
  ASSERT_TRUE(std::filesystem::is_socket(options_.socket_path));
  startServer();
  auto c = connect();
  EXPECT_EQ(c->call(request(1, "echo", {{"a", 1}}))["result"]["a"], 1);
}

TEST_F(ServerTest, RegularFileAtSocketPathIsNotRemoved) {
  std::filesystem::create_directories(dir_ + "/run");
  { std::FILE* f = std::fopen(options_.socket_path.c_str(), "w"); std::fclose(f); }
  Server s(options_);
  auto st = s.listen();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "socket_path_not_socket");
  EXPECT_TRUE(std::filesystem::is_regular_file(options_.socket_path));
}

// ---- JSON-RPC ---------------------------------------------------------------

TEST_F(ServerTest, EchoWithIdsOfEveryKindAndCrLf) {
  startServer();
  auto c = connect();
  EXPECT_EQ(c->call(request(7, "echo", {{"x", "y"}})), json::parse(R"({"jsonrpc":"2.0","id":7,"result":{"x":"y"}})"));
  EXPECT_EQ(c->call(request("abc", "echo"))["id"], "abc");
  EXPECT_EQ(c->call(request(nullptr, "echo"))["id"], nullptr);
  EXPECT_EQ(c->call(request(1.5, "echo"))["id"], 1.5);
  // Absent params become {}; \r\n is fine; empty and blank lines are ignored.
  ASSERT_TRUE(c->send("\n\r\n   \n{\"jsonrpc\":\"2.0\",\"id\":9,\"method\":\"echo\"}\r\n"));
  auto r = c->readJson();
  ASSERT_TRUE(r);
  EXPECT_EQ(*r, json::parse(R"({"jsonrpc":"2.0","id":9,"result":{}})"));
  // UTF-8 passes through.
  EXPECT_EQ(c->call(request(10, "echo", {{"s", "Gesichtsausdruck \xc3\xa4\xe2\x9c\x93"}}))["result"]["s"],
            "Gesichtsausdruck \xc3\xa4\xe2\x9c\x93");
}

TEST_F(ServerTest, InvalidJsonIsParseError) {
  startServer();
  auto c = connect();
  ASSERT_TRUE(c->send("{\"jsonrpc\":\"2.0\",\n"));
  expectError(*c->readJson(), -32700, "invalid_json");
  ASSERT_TRUE(c->send("not json at all\n"));
  expectError(*c->readJson(), -32700, "invalid_json");
  ASSERT_TRUE(c->send("{\"s\":\"\xff\xfe\"}\n"));  // invalid UTF-8
  expectError(*c->readJson(), -32700, "invalid_json");
  // The connection is still good.
  EXPECT_EQ(c->call(request(1, "echo"))["id"], 1);
}

TEST_F(ServerTest, EveryInvalidRequestShape) {
  startServer();
  auto c = connect();
  struct Case {
    const char* line;
    json id;
  };
  const std::vector<Case> cases = {
      {"1", nullptr},
      {"\"echo\"", nullptr},
      {"true", nullptr},
      {"null", nullptr},
      {R"({"foo":"bar"})", nullptr},
      {R"({"id":1,"method":"echo"})", 1},                       // no jsonrpc
      {R"({"jsonrpc":"1.0","id":2,"method":"echo"})", 2},       // wrong version
      {R"({"jsonrpc":2.0,"id":3,"method":"echo"})", 3},         // version not a string
      {R"({"jsonrpc":"2.0","id":4})", 4},                       // no method
      {R"({"jsonrpc":"2.0","id":5,"method":5})", 5},            // method not a string
      {R"({"jsonrpc":"2.0","id":{"a":1},"method":"echo"})", nullptr},  // bad id
      {R"({"jsonrpc":"2.0","id":[1],"method":"echo"})", nullptr},
      {R"({"jsonrpc":"2.0","id":true,"method":"echo"})", nullptr},
      {R"({"jsonrpc":"2.0","id":6,"method":"echo","params":"x"})", 6},  // params not structured
      {R"({"jsonrpc":"2.0","method":5})", nullptr},             // invalid even without id
      {"[]", nullptr},                                          // empty batch
  };
  for (const auto& k : cases) {
    SCOPED_TRACE(k.line);
    ASSERT_TRUE(c->send(std::string(k.line) + "\n"));
    auto r = c->readJson();
    ASSERT_TRUE(r);
    expectError(*r, -32600, "not_jsonrpc", k.id);
  }
}

TEST_F(ServerTest, UnknownMethodAndArrayParams) {
  startServer();
  auto c = connect();
  auto r = c->call(request(1, "no.such"));
  expectError(r, -32601, "unknown_method", 1);
  EXPECT_EQ(r["error"]["data"]["method"], "no.such");

  ASSERT_TRUE(c->send(R"({"jsonrpc":"2.0","id":2,"method":"echo","params":[1,2]})" "\n"));
  r = *c->readJson();
  expectError(r, -32602, "wrong_type", 2);
  EXPECT_EQ(r["error"]["data"]["field"], "params");

  // Errors about notifications are not answered: the next line is id 3's.
  ASSERT_TRUE(c->sendJson(notification("no.such")));
  ASSERT_TRUE(c->send(R"({"jsonrpc":"2.0","method":"echo","params":[1]})" "\n"));
  EXPECT_EQ(c->call(request(3, "echo"))["id"], 3);
}

TEST_F(ServerTest, HandlerErrorsThrowsAndDoubleAnswers) {
  startServer();
  auto c = connect();
  auto r = c->call(request(1, "fail"));
  expectError(r, -32602, "missing", 1);
  EXPECT_EQ(r["error"]["data"]["field"], "x");
  expectError(c->call(request(2, "throw")), -32603, "internal", 2);
  EXPECT_EQ(c->call(request(3, "twice"))["result"]["n"], 1);
  EXPECT_EQ(c->call(request(4, "echo"))["id"], 4);  // no stray second answer before it
}

TEST_F(ServerTest, DroppedReplyIsInternalError) {
  startServer();
  auto c = connect();
  auto r = c->call(request(1, "drop"));
  expectError(r, -32603, "unanswered", 1);
  EXPECT_EQ(r["error"]["data"]["method"], "drop");
}

TEST_F(ServerTest, NotificationsRunButAreNotAnswered) {
  startServer();
  auto c = connect();
  ASSERT_TRUE(c->sendJson(notification("count")));
  ASSERT_TRUE(c->sendJson(notification("drop")));  // no -32603 for a notification either
  EXPECT_EQ(c->call(request(1, "echo"))["id"], 1);
  EXPECT_EQ(counted_, 1);
}

TEST_F(ServerTest, AsyncReplyFromAnotherThread) {
  startServer();
  auto c = connect();
  // Pipelined: the slow one answers last; each gets exactly one answer.
  ASSERT_TRUE(c->sendJson(request(1, "async", {{"delay_ms", 100}})));
  ASSERT_TRUE(c->sendJson(request(2, "async", {{"delay_ms", 10}})));
  ASSERT_TRUE(c->sendJson(request(3, "echo")));
  std::vector<json> ids;
  for (int i = 0; i < 3; ++i) {
    auto r = c->readJson();
    ASSERT_TRUE(r);
    ids.push_back((*r)["id"]);
  }
  EXPECT_EQ(ids, (std::vector<json>{3, 2, 1}));
  EXPECT_FALSE(c->readLine(150ms));
}

// ---- batches ----------------------------------------------------------------

TEST_F(ServerTest, MixedBatch) {
  startServer();
  auto c = connect();
  json batch = json::array({request(1, "echo", {{"a", 1}}), notification("count"),
                            1, request(2, "async", {{"delay_ms", 30}}), request(3, "no.such"),
                            json{{"jsonrpc", "2.0"}, {"id", 4}}});
  ASSERT_TRUE(c->sendJson(batch));
  auto r = c->readJson();
  ASSERT_TRUE(r);
  ASSERT_TRUE(r->is_array()) << r->dump();
  ASSERT_EQ(r->size(), 5u) << r->dump();
  EXPECT_EQ((*r)[0]["result"]["a"], 1);
  expectError((*r)[1], -32600, "not_jsonrpc");
  EXPECT_EQ((*r)[2]["id"], 2);
  EXPECT_EQ((*r)[2]["result"]["echo"]["delay_ms"], 30);
  expectError((*r)[3], -32601, "unknown_method", 3);
  expectError((*r)[4], -32600, "not_jsonrpc", 4);
  EXPECT_EQ(counted_, 1);
}

TEST_F(ServerTest, BatchOfNotificationsGetsNothing) {
  startServer();
  auto c = connect();
  ASSERT_TRUE(c->sendJson(json::array({notification("count"), notification("count"),
                                       notification("no.such")})));
  EXPECT_EQ(c->call(request(1, "echo"))["id"], 1);  // the very next line
  EXPECT_EQ(counted_, 2);
}

TEST_F(ServerTest, BatchOfInvalidElements) {
  startServer();
  auto c = connect();
  ASSERT_TRUE(c->send("[1,2,3]\n"));
  auto r = *c->readJson();
  ASSERT_TRUE(r.is_array());
  ASSERT_EQ(r.size(), 3u);
  for (const auto& e : r) expectError(e, -32600, "not_jsonrpc");
  ASSERT_TRUE(c->send("[[]]\n"));  // a nested batch is an invalid element
  r = *c->readJson();
  ASSERT_TRUE(r.is_array());
  ASSERT_EQ(r.size(), 1u);
}

// ---- framing limits ---------------------------------------------------------

// A request line of exactly `bytes` bytes (before its '\n').
std::string paddedRequest(int id, std::size_t bytes) {
  const std::string head = R"({"jsonrpc":"2.0","id":)" + std::to_string(id) +
                           R"(,"method":"echo","params":{"pad":")";
  const std::string tail = "\"}}";
  return head + std::string(bytes - head.size() - tail.size(), 'p') + tail;
}

TEST_F(ServerTest, LineOfExactlyTheLimitIsProcessed) {
  startServer();
  auto c = connect();
  const std::string line = paddedRequest(1, options_.max_line_bytes);
  ASSERT_EQ(line.size(), std::size_t{1} << 20);
  ASSERT_TRUE(c->send(line + "\n"));
  auto r = c->readJson();
  ASSERT_TRUE(r);
  EXPECT_EQ((*r)["id"], 1);
  EXPECT_EQ((*r)["result"]["pad"], json::parse(line)["params"]["pad"]);
  EXPECT_EQ(c->call(request(2, "echo"))["id"], 2);
}

TEST_F(ServerTest, LineOverTheLimitClosesOnlyThatConnection) {
  startServer();
  auto other = connect();
  EXPECT_EQ(other->call(request(1, "echo"))["id"], 1);

  auto c = connect();
  // One byte over, newline and all: refused.
  ASSERT_TRUE(c->send(paddedRequest(1, options_.max_line_bytes + 1) + "\n"));
  auto r = c->readJson();
  ASSERT_TRUE(r);
  expectError(*r, -32600, "message_too_large");
  EXPECT_TRUE(c->waitClosed());

  // No newline at all, ever: refused without waiting for the rest.
  auto d = connect();
  ASSERT_TRUE(d->send(std::string(options_.max_line_bytes + 1, 'x')));
  r = d->readJson();
  ASSERT_TRUE(r);
  expectError(*r, -32600, "message_too_large");
  EXPECT_TRUE(d->waitClosed());
  d->send(std::string(1000, 'x'));  // EPIPE, never SIGPIPE

  EXPECT_EQ(other->call(request(2, "echo"))["id"], 2);
  EXPECT_TRUE(waitFor([&] { return server_->connections() == 1; }));
}

TEST_F(ServerTest, ClientVanishingMidLineDisturbsNobody) {
  startServer();
  auto other = connect();
  std::uint64_t gone_id = 0;
  {
    auto c = connect();
    gone_id = c->call(request(1, "whoami"))["result"]["connection"];
    ASSERT_TRUE(c->send(R"({"jsonrpc":"2.0","id":2,"method":"ec)"));
  }
  // And one that leaves while its (large) answer is being written.
  {
    auto c = connect();
    ASSERT_TRUE(c->sendJson(request(1, "big", {{"n", 4 << 20}})));
    std::this_thread::sleep_for(20ms);
  }
  EXPECT_EQ(other->call(request(3, "echo"))["id"], 3);
  EXPECT_TRUE(waitFor([&] { return server_->connections() == 1; }));
  std::lock_guard lock(disconnected_mutex_);
  EXPECT_NE(std::find(disconnected_.begin(), disconnected_.end(), gone_id), disconnected_.end());
}

// ---- load -------------------------------------------------------------------

TEST_F(ServerTest, ThirtyTwoClientsConcurrently) {
  startServer();
  constexpr int kClients = 32;
  constexpr int kRequests = 50;
  std::atomic<int> good{0};
  std::vector<std::thread> threads;
  for (int t = 0; t < kClients; ++t) {
    threads.emplace_back([&, t] {
      Client c(options_.socket_path);
      if (!c.connected()) return;
      for (int i = 0; i < kRequests; ++i) {
        const std::string id = std::to_string(t) + ":" + std::to_string(i);
        if (!c.sendJson(request(id, i % 5 == 0 ? "async" : "echo", {{"t", t}, {"i", i}, {"delay_ms", 1}})))
          return;
        auto r = c.readJson();
        if (!r || (*r)["id"] != id) return;
        const json& res = i % 5 == 0 ? (*r)["result"]["echo"] : (*r)["result"];
        if (res["t"] == t && res["i"] == i) ++good;
      }
    });
  }
  for (auto& th : threads) th.join();
  EXPECT_EQ(good, kClients * kRequests);
}

TEST_F(ServerTest, ConnectionLimit) {
  options_.max_connections = 2;
  startServer();
  auto a = connect();
  auto b = connect();
  EXPECT_EQ(a->call(request(1, "echo"))["id"], 1);
  EXPECT_EQ(b->call(request(1, "echo"))["id"], 1);
  auto c = connect();
  auto r = c->readJson();
  ASSERT_TRUE(r);
  expectError(*r, -32001, "too_many_connections");
  EXPECT_TRUE(c->waitClosed());
  EXPECT_EQ(server_->connectionsRefused(), 1u);
  EXPECT_EQ(server_->connections(), 2u);
  a.reset();
  ASSERT_TRUE(waitFor([&] { return server_->connections() == 1; }));
  auto d = connect();
  EXPECT_EQ(d->call(request(5, "echo"))["id"], 5);
}

TEST_F(ServerTest, PipeliningClientIsSlowedNotCut) {
  options_.max_pending_bytes = 1 << 20;
  startServer();
  auto c = connect();
  constexpr int kCount = 40;  // 40 x 100 kB of answers, far over the cap
  std::string lines;
  for (int i = 0; i < kCount; ++i) lines += request(i, "big", {{"n", 100000}}).dump() + "\n";
  ASSERT_TRUE(c->send(lines));
  std::this_thread::sleep_for(100ms);  // let the server run into its limit
  for (int i = 0; i < kCount; ++i) {
    auto r = c->readJson();
    ASSERT_TRUE(r) << i;
    EXPECT_EQ((*r)["id"], i);
  }
  EXPECT_EQ(server_->slowClientsClosed(), 0u);
}

TEST_F(ServerTest, ClientNotReadingAnswersIsClosedAtTheCap) {
  options_.max_pending_bytes = 1 << 20;
  startServer();
  auto other = connect();
  auto c = connect();
  for (int i = 0; i < 20; ++i) ASSERT_TRUE(c->sendJson(request(i, "async_big", {{"n", 200000}})));
  ASSERT_TRUE(waitFor([&] { return server_->slowClientsClosed() == 1; }));
  EXPECT_TRUE(c->waitClosed());
  EXPECT_EQ(other->call(request(1, "echo"))["id"], 1);
}

// ---- lock -------------------------------------------------------------------

TEST_F(ServerTest, LockHookGuardsMutatingMethodsOnly) {
  startServer();
  auto c = connect();
  auto r = c->call(request(1, "mutate", {{"x", 1}}));
  expectError(r, -32004, "locked", 1);
  EXPECT_EQ(r["error"]["message"], "The rig is locked by console-1.");
  EXPECT_EQ(c->call(request(2, "mutate", {{"lock_key", "k"}}))["result"]["done"], true);
  EXPECT_EQ(lock_checks_, 2);
  EXPECT_EQ(c->call(request(3, "echo"))["id"], 3);
  EXPECT_EQ(lock_checks_, 2);  // read-only methods never reach it
}

// ---- events -----------------------------------------------------------------

std::vector<json> readEvents(Client& c, std::size_t n) {
  std::vector<json> out;
  while (out.size() < n) {
    auto r = c.readJson(2s);
    if (!r) break;
    out.push_back(*r);
  }
  return out;
}

TEST_F(ServerTest, EventFanOutByTopicPrefix) {
  startServer();
  auto takes = connect();
  auto shots = connect();
  auto all = connect();
  auto star = connect();
  auto none = connect();
  EXPECT_EQ(takes->call(request(1, "events.subscribe", {{"topics", {"take."}}}))["result"]["subscribed"],
            json({"take."}));
  EXPECT_EQ(shots->call(request(1, "events.subscribe", {{"topics", {"shot", "device."}}}))["result"]["subscribed"],
            json({"shot", "device."}));
  EXPECT_EQ(all->call(request(1, "events.subscribe"))["result"]["subscribed"], json({""}));
  EXPECT_EQ(star->call(request(1, "events.subscribe", {{"topics", {"*"}}}))["result"]["subscribed"],
            json({""}));

  const auto s1 = server_->publish("take.started", {{"take_id", "t1"}});
  const auto s2 = server_->publish("shot.completed", {{"take_id", "t1"}, {"shot", 1}});
  const auto s3 = server_->publish("state.changed", {{"state", "capturing"}});
  EXPECT_EQ(s2, s1 + 1);
  EXPECT_EQ(s3, s2 + 1);

  auto t = readEvents(*takes, 1);
  ASSERT_EQ(t.size(), 1u);
  EXPECT_EQ(t[0]["jsonrpc"], "2.0");
  EXPECT_EQ(t[0]["method"], "event");
  EXPECT_FALSE(t[0].contains("id"));
  EXPECT_EQ(t[0]["params"]["type"], "take.started");
  EXPECT_EQ(t[0]["params"]["seq"], s1);
  EXPECT_EQ(t[0]["params"]["take_id"], "t1");
  EXPECT_TRUE(std::regex_match(t[0]["params"]["time"].get<std::string>(),
                               std::regex(R"(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z)")))
      << t[0].dump();
  EXPECT_TRUE(t[0]["params"]["time_ns"].is_number_integer());

  auto s = readEvents(*shots, 1);
  ASSERT_EQ(s.size(), 1u);
  EXPECT_EQ(s[0]["params"]["seq"], s2);
  EXPECT_EQ(s[0]["params"]["shot"], 1);

  for (auto* c : {all.get(), star.get()}) {
    auto e = readEvents(*c, 3);
    ASSERT_EQ(e.size(), 3u);
    EXPECT_EQ(e[0]["params"]["seq"], s1);
    EXPECT_EQ(e[1]["params"]["seq"], s2);
    EXPECT_EQ(e[2]["params"]["seq"], s3);
  }
  // Nothing extra anywhere, nothing at all for the unsubscribed.
  EXPECT_FALSE(takes->readLine(50ms));
  EXPECT_FALSE(shots->readLine(10ms));
  EXPECT_FALSE(none->readLine(10ms));

  // Unsubscribe (extension) stops the stream.
  EXPECT_EQ(all->call(request(2, "events.unsubscribe"))["result"]["subscribed"], json::array());
  server_->publish("take.completed", json::object());
  EXPECT_EQ(readEvents(*takes, 1).size(), 1u);
  EXPECT_FALSE(all->readLine(50ms));
}

TEST_F(ServerTest, SubscribeValidatesTopics) {
  startServer();
  auto c = connect();
  auto r = c->call(request(1, "events.subscribe", {{"topics", "take."}}));
  expectError(r, -32602, "wrong_type", 1);
  EXPECT_EQ(r["error"]["data"]["field"], "topics");
  r = c->call(request(2, "events.subscribe", {{"topics", {"take.", 3}}}));
  expectError(r, -32602, "wrong_type", 2);
  EXPECT_EQ(r["error"]["data"]["field"], "topics");
}

TEST_F(ServerTest, SlowSubscriberLosesOldestAndIsTold) {
  options_.event_buffer = 64;
  startServer();
  auto slow = connect();
  auto fast = connect();
  ASSERT_TRUE(slow->call(request(1, "events.subscribe"))["result"].is_object());
  ASSERT_TRUE(fast->call(request(1, "events.subscribe"))["result"].is_object());

  std::atomic<std::uint64_t> fast_count{0};
  std::atomic<bool> fast_in_order{true};
  std::atomic<bool> fast_saw_drop{false};
  constexpr std::uint64_t kEvents = 4000;
  std::thread reader([&] {
    std::uint64_t expect = 1;
    while (fast_count < kEvents) {
      auto r = fast->readJson(5s);
      if (!r) break;
      if ((*r)["params"]["type"] == "events.dropped") fast_saw_drop = true;
      if ((*r)["params"]["seq"] != expect++) fast_in_order = false;
      ++fast_count;
    }
  });

  const std::string payload(300, 'f');  // fills the slow client's socket sooner
  std::vector<std::chrono::nanoseconds> took;
  for (std::uint64_t i = 1; i <= kEvents; ++i) {
    const auto t0 = std::chrono::steady_clock::now();
    const auto seq = server_->publish("shot.completed", {{"shot", i}, {"payload", payload}});
    took.push_back(std::chrono::steady_clock::now() - t0);
    ASSERT_EQ(seq, i);
    // Keep the fast reader within its buffer, so any loss is the slow one's.
    const auto deadline = std::chrono::steady_clock::now() + 5s;
    while (fast_count + 32 < i && std::chrono::steady_clock::now() < deadline)
      std::this_thread::sleep_for(20us);
    ASSERT_GE(fast_count + 32, i) << "fast subscriber stalled";
  }
  reader.join();
  EXPECT_EQ(fast_count, kEvents);
  EXPECT_TRUE(fast_in_order);
  EXPECT_FALSE(fast_saw_drop);
  // publish() never waits for a client. Loose bounds: the machine may be
  // busy (sanitizers, parallel builds), but a wait on the stuck slow client
  // would never end at all.
  std::sort(took.begin(), took.end());
  EXPECT_LT(took[took.size() / 2], std::chrono::milliseconds(1));
  EXPECT_LT(took.back(), std::chrono::seconds(2));
  std::printf("publish(): median %lld ns, p99 %lld ns, max %lld ns\n",
              static_cast<long long>(took[took.size() / 2].count()),
              static_cast<long long>(took[took.size() * 99 / 100].count()),
              static_cast<long long>(took.back().count()));

  const std::uint64_t dropped = server_->eventsDropped();
  EXPECT_GT(dropped, 0u);

  // Now the slow one reads: every event is either received or counted, in
  // order, with a notice just before each gap.
  std::uint64_t received = 0;
  std::uint64_t told = 0;
  std::uint64_t last_seq = 0;
  std::uint64_t notices = 0;
  std::uint64_t gap_ends_at = 0;  // 0: no notice pending
  while (last_seq < kEvents) {
    auto r = slow->readJson(5s);
    ASSERT_TRUE(r) << "after seq " << last_seq;
    const json& p = (*r)["params"];
    if (p["type"] == "events.dropped") {
      ++notices;
      told += p["count"].get<std::uint64_t>();
      EXPECT_EQ(p["seq"], p["last_seq"]);
      EXPECT_GE(p["last_seq"].get<std::uint64_t>(), last_seq + p["count"].get<std::uint64_t>());
      gap_ends_at = p["last_seq"].get<std::uint64_t>();
      continue;
    }
    const auto seq = p["seq"].get<std::uint64_t>();
    if (gap_ends_at != 0) {
      EXPECT_EQ(seq, gap_ends_at + 1);
      gap_ends_at = 0;
    } else {
      EXPECT_EQ(seq, last_seq + 1);
    }
    last_seq = seq;
    ++received;
  }
  EXPECT_GE(notices, 1u);
  EXPECT_EQ(told, dropped);
  EXPECT_EQ(received + told, kEvents);
  EXPECT_FALSE(slow->readLine(50ms));
}

TEST_F(ServerTest, PublishWithoutSubscribersStillCountsSeq) {
  startServer();
  EXPECT_EQ(server_->publish("a", json::object()), 1u);
  EXPECT_EQ(server_->publish("b", nullptr), 2u);
  auto c = connect();
  ASSERT_TRUE(c->call(request(1, "events.subscribe", {{"topics", {"c"}}}))["result"].is_object());
  EXPECT_EQ(server_->publish("c", {{"k", 1}}), 3u);
  auto e = c->readJson();
  ASSERT_TRUE(e);
  EXPECT_EQ((*e)["params"]["seq"], 3);
  EXPECT_EQ((*e)["params"]["k"], 1);
}

// events.history (extension): the last event_history events, published
// with or without subscribers, filtered by after_seq, topics and limit.
TEST_F(ServerTest, EventHistoryKeepsTheRecentEvents) {
  options_.event_history = 4;
  startServer();
  auto c = connect();
  auto r = c->call(request(1, "events.history"));
  ASSERT_TRUE(r.contains("result")) << r.dump();
  EXPECT_EQ(r["result"]["events"], json::array());
  EXPECT_EQ(r["result"]["last_seq"], 0);
  EXPECT_EQ(r["result"]["oldest_seq"], 1);
  EXPECT_EQ(r["result"]["truncated"], false);
  const auto run = r["result"]["run_id"];
  ASSERT_TRUE(run.is_string() && run.get<std::string>().size() == 16) << r.dump();

  for (int i = 1; i <= 6; ++i) server_->publish(i % 2 ? "take.started" : "shot.completed", {{"i", i}});
  r = c->call(request(2, "events.history"))["result"];
  ASSERT_EQ(r["events"].size(), 4u) << r.dump();  // 1 and 2 fell out of the ring
  EXPECT_EQ(r["events"][0]["seq"], 3);
  EXPECT_EQ(r["events"][0]["i"], 3);
  EXPECT_EQ(r["events"][0]["type"], "take.started");
  EXPECT_TRUE(r["events"][0]["time"].is_string());
  EXPECT_TRUE(r["events"][0]["time_ns"].is_number_integer());
  EXPECT_EQ(r["events"][3]["seq"], 6);
  EXPECT_EQ(r["last_seq"], 6);
  EXPECT_EQ(r["oldest_seq"], 3);
  EXPECT_EQ(r["truncated"], true);  // events 1 and 2 are gone
  EXPECT_EQ(r["run_id"], run);  // the same daemon run

  r = c->call(request(3, "events.history", {{"after_seq", 4}}))["result"];
  ASSERT_EQ(r["events"].size(), 2u) << r.dump();
  EXPECT_EQ(r["events"][0]["seq"], 5);
  EXPECT_EQ(r["truncated"], false);
  r = c->call(request(4, "events.history", {{"after_seq", 6}}))["result"];
  EXPECT_EQ(r["events"], json::array());
  EXPECT_EQ(r["truncated"], false);

  r = c->call(request(5, "events.history", {{"topics", {"shot."}}}))["result"];
  ASSERT_EQ(r["events"].size(), 2u) << r.dump();
  EXPECT_EQ(r["events"][0]["seq"], 4);
  EXPECT_EQ(r["events"][1]["seq"], 6);

  r = c->call(request(6, "events.history", {{"limit", 1}, {"after_seq", 3}}))["result"];
  ASSERT_EQ(r["events"].size(), 1u) << r.dump();
  EXPECT_EQ(r["events"][0]["seq"], 6);  // the newest
  EXPECT_EQ(r["truncated"], true);

  // The same event, live and from the history, is the same object.
  ASSERT_TRUE(c->call(request(7, "events.subscribe"))["result"].is_object());
  const auto seq = server_->publish("state.changed", {{"state", "idle"}});
  auto live = c->readJson();
  ASSERT_TRUE(live);
  r = c->call(request(8, "events.history", {{"after_seq", seq - 1}}))["result"];
  ASSERT_EQ(r["events"].size(), 1u);
  EXPECT_EQ(r["events"][0], (*live)["params"]);

  expectError(c->call(request(9, "events.history", {{"after_seq", -1}})), -32602, "wrong_type", 9);
  expectError(c->call(request(10, "events.history", {{"limit", 0}})), -32602, "wrong_type", 10);
  expectError(c->call(request(11, "events.history", {{"limit", "3"}})), -32602, "wrong_type", 11);
  expectError(c->call(request(14, "events.history", {{"after_seq", 1.5}})), -32602, "wrong_type", 14);
  // Numbers beyond int64 are whole numbers too: nothing after them, no limit cut.
  r = c->call(json::parse(R"({"jsonrpc":"2.0","id":15,"method":"events.history",)"
                          R"("params":{"after_seq":18446744073709551615,"limit":18446744073709551615}})"))["result"];
  EXPECT_EQ(r["events"], json::array()) << r.dump();
  expectError(c->call(request(12, "events.history", {{"topics", "take."}})), -32602, "wrong_type", 12);
  auto u = c->call(request(13, "events.history", {{"since", 1}}));
  expectError(u, -32602, "unknown_field", 13);
  EXPECT_EQ(u["error"]["data"]["field"], "since");
  EXPECT_EQ(server_->methodTable().count("events.history"), 1u);
}

TEST_F(ServerTest, EventHistoryZeroKeepsNothing) {
  options_.event_history = 0;
  startServer();
  server_->publish("a", json::object());
  auto c = connect();
  auto r = c->call(request(1, "events.history"))["result"];
  EXPECT_EQ(r["events"], json::array());
  EXPECT_EQ(r["last_seq"], 1);
  EXPECT_EQ(r["truncated"], true);
}

TEST_F(ServerTest, StopClosesClientsAndCallsOnDisconnect) {
  startServer();
  auto c = connect();
  const std::uint64_t id = c->call(request(1, "whoami"))["result"]["connection"];
  server_->stop();
  EXPECT_TRUE(c->waitClosed());
  std::lock_guard lock(disconnected_mutex_);
  EXPECT_EQ(disconnected_, std::vector<std::uint64_t>{id});
}

TEST_F(ServerTest, RepliesOutlivingTheServerAreHarmless) {
  startServer();
  auto c = connect();
  ASSERT_TRUE(c->sendJson(request(1, "stash")));
  ASSERT_TRUE(c->sendJson(request(2, "async", {{"delay_ms", 50}})));
  ASSERT_TRUE(waitFor([&] {
    std::lock_guard lock(stash_mutex_);
    return stashed_ != nullptr;
  }));
  server_->stop();
  {
    std::lock_guard lock(threads_mutex_);
    for (auto& t : threads_) t.join();  // the async reply lands on a stopped server
    threads_.clear();
  }
  server_.reset();
  std::lock_guard lock(stash_mutex_);
  stashed_->result({{"late", true}});  // the server is gone: ignored
  stashed_.reset();
}

}  // namespace
}  // namespace polarig::protocol
