// A fake polarigd for the CLI tests: a thread serving a Unix socket in a temp
// directory, one connection at a time, answering each request line with the
// handler registered for its method (canned results, errors, pushed events,
// silence for timeouts, a closed socket for a vanished daemon).
// Thread-safety: thread-safe (handlers run on the server thread; on(),
// requests() and waitForRequests() may be called from the test thread).
#pragma once

#include <poll.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <chrono>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <functional>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace polarig::cli::testing {

using nlohmann::json;

// One accepted connection, as a handler sees it.
class FakeConnection {
 public:
  explicit FakeConnection(int fd) : fd_(fd) {}

  void sendRaw(const std::string& bytes) {
    if (fd_ < 0) return;
    std::size_t off = 0;
    while (off < bytes.size()) {
      const ssize_t n = ::send(fd_, bytes.data() + off, bytes.size() - off, MSG_NOSIGNAL);
      if (n <= 0) return;
      off += static_cast<std::size_t>(n);
    }
  }
  void send(const json& msg) { sendRaw(msg.dump() + "\n"); }
  void result(const json& req, const json& result) {
    send({{"jsonrpc", "2.0"}, {"id", req.at("id")}, {"result", result}});
  }
  void error(const json& req, int code, const std::string& message, const std::string& reason) {
    send({{"jsonrpc", "2.0"},
          {"id", req.at("id")},
          {"error", {{"code", code}, {"message", message}, {"data", {{"reason", reason}}}}}});
  }
  // An event notification; seq counts up per connection, time is epoch seconds.
  void event(const std::string& type, json fields) {
    fields["seq"] = ++seq_;
    fields["time"] = 1797000000.0 + 0.1 * static_cast<double>(seq_);
    fields["type"] = type;
    send({{"jsonrpc", "2.0"}, {"method", "event"}, {"params", fields}});
  }
  // The daemon vanishing: the client sees EOF.
  void close() {
    if (fd_ >= 0) ::close(fd_);
    fd_ = -1;
  }
  bool open() const { return fd_ >= 0; }

 private:
  int fd_;
  int seq_ = 0;
};

class FakeServer {
 public:
  using Handler = std::function<void(const json& request, FakeConnection& conn)>;

  FakeServer() {
    char tmpl[] = "/tmp/polarig-cli-test-XXXXXX";
    if (::mkdtemp(tmpl) == nullptr) throw std::runtime_error("mkdtemp failed");
    dir_ = tmpl;
    path_ = dir_ + "/polarigd.sock";
    listen_fd_ = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
    sockaddr_un addr{};
    addr.sun_family = AF_UNIX;
    std::strncpy(addr.sun_path, path_.c_str(), sizeof(addr.sun_path) - 1);
    if (::bind(listen_fd_, reinterpret_cast<const sockaddr*>(&addr), sizeof(addr)) != 0 ||
        ::listen(listen_fd_, 8) != 0)
      throw std::runtime_error("bind/listen failed");
    if (::pipe(stop_pipe_) != 0) throw std::runtime_error("pipe failed");
    // The subscription every follower makes; tests override it when needed.
    on("events.subscribe", [](const json& req, FakeConnection& c) {
      c.result(req, {{"subscribed", req["params"].value("topics", json::array())}});
    });
    thread_ = std::thread([this] { run(); });
  }

  ~FakeServer() {
    const char b = 'x';
    [[maybe_unused]] ssize_t n = ::write(stop_pipe_[1], &b, 1);
    thread_.join();
    ::close(listen_fd_);
    ::close(stop_pipe_[0]);
    ::close(stop_pipe_[1]);
    std::error_code ec;
    std::filesystem::remove_all(dir_, ec);
  }

  FakeServer(const FakeServer&) = delete;
  FakeServer& operator=(const FakeServer&) = delete;

  const std::string& path() const { return path_; }
  const std::string& dir() const { return dir_; }

  void on(const std::string& method, Handler h) {
    std::lock_guard<std::mutex> lock(mu_);
    handlers_[method] = std::move(h);
  }
  // Answers `method` with a fixed result.
  void reply(const std::string& method, json result) {
    on(method, [result](const json& req, FakeConnection& c) { c.result(req, result); });
  }

  std::vector<json> requests() const {
    std::lock_guard<std::mutex> lock(mu_);
    return requests_;
  }
  std::vector<std::string> methods() const {
    std::vector<std::string> out;
    for (const auto& r : requests()) out.push_back(r.value("method", ""));
    return out;
  }
  bool waitForRequests(std::size_t n, std::chrono::milliseconds timeout) {
    std::unique_lock<std::mutex> lock(mu_);
    return cv_.wait_for(lock, timeout, [&] { return requests_.size() >= n; });
  }

 private:
  void run() {
    for (;;) {
      pollfd fds[2] = {{listen_fd_, POLLIN, 0}, {stop_pipe_[0], POLLIN, 0}};
      if (::poll(fds, 2, -1) < 0) continue;
      if (fds[1].revents) return;
      if (!(fds[0].revents & POLLIN)) continue;
      const int fd = ::accept4(listen_fd_, nullptr, nullptr, SOCK_CLOEXEC);
      if (fd < 0) continue;
      if (!serve(fd)) return;
    }
  }

  // Serves one connection until the client or a handler closes it; false
  // when the server is being stopped.
  bool serve(int fd) {
    FakeConnection conn(fd);
    std::string buffer;
    for (;;) {
      pollfd fds[2] = {{fd, POLLIN, 0}, {stop_pipe_[0], POLLIN, 0}};
      if (::poll(fds, 2, -1) < 0) continue;
      if (fds[1].revents) {
        conn.close();
        return false;
      }
      char chunk[4096];
      const ssize_t n = ::recv(fd, chunk, sizeof(chunk), 0);
      if (n <= 0) {
        conn.close();
        return true;
      }
      buffer.append(chunk, static_cast<std::size_t>(n));
      for (auto nl = buffer.find('\n'); nl != std::string::npos; nl = buffer.find('\n')) {
        const std::string line = buffer.substr(0, nl);
        buffer.erase(0, nl + 1);
        json req = json::parse(line, nullptr, false);
        Handler h;
        {
          std::lock_guard<std::mutex> lock(mu_);
          requests_.push_back(req);
          auto it = handlers_.find(req.is_object() ? req.value("method", "") : "");
          if (it != handlers_.end()) h = it->second;
        }
        cv_.notify_all();
        if (h)
          h(req, conn);
        else if (req.is_object() && req.contains("id"))
          conn.send({{"jsonrpc", "2.0"},
                     {"id", req["id"]},
                     {"error",
                      {{"code", -32601},
                       {"message", "No such method."},
                       {"data", {{"reason", "unknown_method"}}}}}});
        if (!conn.open()) return true;
      }
    }
  }

  std::string dir_;
  std::string path_;
  int listen_fd_ = -1;
  int stop_pipe_[2] = {-1, -1};
  mutable std::mutex mu_;
  std::condition_variable cv_;
  std::map<std::string, Handler> handlers_;
  std::vector<json> requests_;
  std::thread thread_;
};

}  // namespace polarig::cli::testing
