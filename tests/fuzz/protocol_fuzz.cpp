// Fuzz target: the JSON-RPC server's line framer and dispatch, through a real
// protocol::Server on a Unix socket (the same bytes a client would send).
// The input is sent as-is, then "\n" and a sentinel request; the target reads
// until the sentinel's answer (or until the server closes the connection,
// which only a line over max_line_bytes may cause).
// Invariants:
//  - every line the server sends is JSON: a response {jsonrpc "2.0", id,
//    exactly one of result/error, error {code int, message string, data
//    {reason string}}}, a non-empty batch of those, or an event notification;
//  - the sentinel is answered within the deadline (no hang, no lost request),
//    unless the connection was closed right after a message_too_large error;
//  - once a client closes, the server drops its connection (none leaks).
// The methods registered cover the dispatch paths: answered at once, answered
// later from another thread, answered twice, dropped unanswered, throwing,
// mutating behind a lock check, and publishing events.
#include <poll.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <deque>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <string_view>
#include <thread>

#include <nlohmann/json.hpp>
#include <spdlog/spdlog.h>

#include "fuzz_check.h"
#include "polarig/protocol/server.h"

namespace {

using json = nlohmann::json;
using namespace std::chrono_literals;
using polarig::protocol::Call;
using polarig::protocol::Reply;

// Generous: the replay runs on a loaded CI machine, and a miss is a finding.
constexpr auto kDeadline = 20s;
constexpr std::size_t kMaxLineBytes = 2048;  // small, so the fuzzer reaches the limit

// Answers replies handed to it from its own thread (the deferred path).
class LaterAnswers {
 public:
  LaterAnswers() : thread_([this] { run(); }) {}
  ~LaterAnswers() {
    {
      std::lock_guard lock(mutex_);
      stop_ = true;
    }
    cv_.notify_one();
    thread_.join();
  }
  void add(std::shared_ptr<Reply> reply, json params) {
    {
      std::lock_guard lock(mutex_);
      queue_.emplace_back(std::move(reply), std::move(params));
    }
    cv_.notify_one();
  }

 private:
  void run() {
    std::unique_lock lock(mutex_);
    for (;;) {
      cv_.wait(lock, [&] { return stop_ || !queue_.empty(); });
      if (queue_.empty()) return;
      auto [reply, params] = std::move(queue_.front());
      queue_.pop_front();
      lock.unlock();
      if (params.contains("fail"))
        reply->error(polarig::makeError(polarig::ErrorCode::DeviceFault, "fuzz_fault", "later fault"));
      else
        reply->result({{"later", std::move(params)}});
      reply.reset();
      lock.lock();
    }
  }

  std::mutex mutex_;
  std::condition_variable cv_;
  std::deque<std::pair<std::shared_ptr<Reply>, json>> queue_;
  bool stop_ = false;
  std::thread thread_;
};

struct Fixture {
  polarig::protocol::Server* server = nullptr;
  LaterAnswers* later = nullptr;
  std::string socket_path;
};

// Built once per process and never torn down (libFuzzer exits without
// unwinding; the temp dir goes at exit).
Fixture& fixture() {
  static Fixture* f = [] {
    spdlog::set_level(spdlog::level::off);  // the server logs every bad line
    auto* fx = new Fixture;
    fx->socket_path = (polarig::fuzz::processTempDir("/tmp", "polarig-fuzz-proto") / "s.sock").string();
    polarig::protocol::ServerOptions options;
    options.socket_path = fx->socket_path;
    options.max_line_bytes = kMaxLineBytes;
    options.event_buffer = 8;  // small, so events.dropped is reached
    fx->server = new polarig::protocol::Server(options);
    fx->later = new LaterAnswers;
    auto* server = fx->server;
    auto* later = fx->later;
    server->addMethod("echo", [](Call& c) { c.reply->result(c.params); }, false);
    server->addMethod("later", [later](Call& c) { later->add(c.reply, c.params); }, false);
    server->addMethod("twice", [](Call& c) {
      c.reply->result({{"first", true}});
      c.reply->error(polarig::makeError(polarig::ErrorCode::Internal, "", ""));
    }, false);
    server->addMethod("drop", [](Call& c) { c.reply.reset(); }, false);
    server->addMethod("throw", [](Call& c) {
      if (c.params.contains("int")) throw 7;
      throw std::runtime_error("fuzz handler threw");
    }, false);
    server->addMethod("set", [](Call& c) { c.reply->result({{"set", c.params.size()}}); }, true);
    server->addMethod("publish", [server](Call& c) {
      const std::string type = c.params.value("type", std::string("fuzz.event"));
      const int count = std::min(c.params.value("count", 1), 64);
      std::uint64_t seq = 0;
      for (int i = 0; i < count; ++i) seq = server->publish(type, c.params);
      c.reply->result({{"seq", seq}});
    }, false);
    server->addMethod("invalid_utf8", [](Call& c) { c.reply->result({{"name", "\xff\xfe bad"}}); }, false);
    server->setLockCheck([](const json& params) -> std::optional<polarig::Error> {
      auto it = params.find("lock");
      if (it != params.end() && *it != "mine")
        return polarig::makeError(polarig::ErrorCode::Locked, "locked", "held by another client");
      return std::nullopt;
    });
    FUZZ_CHECK(server->listen().ok());
    server->start();
    return fx;
  }();
  return *f;
}

bool isResponse(const json& r) {
  if (!r.is_object() || r.value("jsonrpc", json()) != "2.0" || !r.contains("id")) return false;
  const json& id = r.at("id");
  if (!id.is_string() && !id.is_number() && !id.is_null()) return false;
  if (r.contains("result") == r.contains("error")) return false;
  if (r.contains("error")) {
    const json& e = r.at("error");
    if (!e.is_object() || !e.contains("code") || !e.at("code").is_number_integer()) return false;
    if (!e.contains("message") || !e.at("message").is_string()) return false;
    if (!e.contains("data") || !e.at("data").is_object()) return false;
    const json& data = e.at("data");
    if (!data.contains("reason") || !data.at("reason").is_string()) return false;
  }
  return r.size() == 3;
}

bool isEvent(const json& m) {
  if (!m.is_object() || m.value("jsonrpc", json()) != "2.0" || m.value("method", json()) != "event")
    return false;
  if (m.contains("id") || !m.contains("params")) return false;
  const json& p = m.at("params");
  return p.is_object() && p.contains("type") && p.at("type").is_string() && p.contains("seq") &&
         p.at("seq").is_number_unsigned();
}

int connectTo(const std::string& path) {
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  std::memcpy(addr.sun_path, path.c_str(), path.size() + 1);
  const auto deadline = std::chrono::steady_clock::now() + kDeadline;
  for (;;) {
    const int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
    FUZZ_CHECK(fd >= 0);
    if (::connect(fd, reinterpret_cast<const sockaddr*>(&addr), sizeof addr) == 0) return fd;
    const int err = errno;
    ::close(fd);
    FUZZ_CHECK(err == EAGAIN);  // backlog full: retry
    FUZZ_CHECK(std::chrono::steady_clock::now() < deadline);
    std::this_thread::sleep_for(1ms);
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  Fixture& fx = fixture();
  static std::uint64_t round = 0;
  const std::string sentinel_id = "fuzz-sentinel-" + std::to_string(++round);
  std::string out(reinterpret_cast<const char*>(data), size);
  out += "\n{\"jsonrpc\":\"2.0\",\"id\":\"" + sentinel_id + "\",\"method\":\"echo\"}\n";

  // The server drops closed connections as it notices them (not waited for
  // here: each wait costs a context switch, and the machine is shared); a
  // few may still be closing, never more.
  for (const auto start = std::chrono::steady_clock::now(); fx.server->connections() > 4;) {
    FUZZ_CHECK(std::chrono::steady_clock::now() - start < kDeadline);
    std::this_thread::sleep_for(1ms);
  }
  const int fd = connectTo(fx.socket_path);
  std::size_t sent = 0;
  std::string in;
  bool sentinel_seen = false, closed_by_server = false, too_large_seen = false;
  const auto deadline = std::chrono::steady_clock::now() + kDeadline;
  while (!sentinel_seen && !closed_by_server) {
    FUZZ_CHECK(std::chrono::steady_clock::now() < deadline);
    pollfd p{fd, static_cast<short>(POLLIN | (sent < out.size() ? POLLOUT : 0)), 0};
    if (::poll(&p, 1, 100) < 0) FUZZ_CHECK(errno == EINTR);
    if (sent < out.size() && (p.revents & POLLOUT)) {
      const ssize_t n = ::send(fd, out.data() + sent, out.size() - sent, MSG_NOSIGNAL);
      if (n > 0) sent += static_cast<std::size_t>(n);
      // EPIPE/ECONNRESET: the server closed (a line too long); read what it said.
      else if (n < 0 && errno != EAGAIN && errno != EINTR) FUZZ_CHECK(errno == EPIPE || errno == ECONNRESET);
    }
    if (p.revents & (POLLIN | POLLHUP | POLLERR)) {
      char buf[65536];
      const ssize_t n = ::recv(fd, buf, sizeof buf, 0);
      if (n == 0 || (n < 0 && errno == ECONNRESET)) closed_by_server = true;
      if (n > 0) in.append(buf, static_cast<std::size_t>(n));
    }
    for (std::size_t nl; (nl = in.find('\n')) != std::string::npos; in.erase(0, nl + 1)) {
      const json m = json::parse(std::string_view(in).substr(0, nl), nullptr, false);
      FUZZ_CHECK(!m.is_discarded());
      if (m.is_array()) {
        FUZZ_CHECK(!m.empty());
        for (const json& r : m) FUZZ_CHECK(isResponse(r));
        continue;
      }
      FUZZ_CHECK(isResponse(m) || isEvent(m));
      if (m.contains("id") && m.at("id") == sentinel_id && m.contains("result")) sentinel_seen = true;
      if (m.contains("error") && m.at("error").at("data").at("reason") == "message_too_large")
        too_large_seen = true;
    }
  }
  FUZZ_CHECK(sentinel_seen || too_large_seen);
  ::close(fd);
  return 0;
}
