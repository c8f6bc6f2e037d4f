// Clients for the network transports' tests, independent of the CLI's:
// raw TCP lines, raw HTTP/1.1 (so oversized and malformed requests can be
// sent byte for byte) and a WebSocket (Beast, every wait with a deadline).
// Thread-bound.
#pragma once

#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <arpa/inet.h>

#include <chrono>
#include <cstring>
#include <optional>
#include <string>

#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wnull-dereference"
#include <boost/asio.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/websocket.hpp>
#pragma GCC diagnostic pop
#include <nlohmann/json.hpp>

namespace polarig::nettest {

using json = nlohmann::json;
using namespace std::chrono_literals;

// "127.0.0.1:41913" -> port
inline int portOf(const std::string& address) { return std::stoi(address.substr(address.rfind(':') + 1)); }

inline int connectTcp(int port) {
  const int fd = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_port = htons(static_cast<uint16_t>(port));
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  if (::connect(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0) {
    ::close(fd);
    return -1;
  }
  return fd;
}

// Line-delimited JSON-RPC over TCP, as on the Unix socket.
class TcpClient {
 public:
  explicit TcpClient(int port) : fd_(connectTcp(port)) {}
  ~TcpClient() {
    if (fd_ >= 0) ::close(fd_);
  }
  TcpClient(const TcpClient&) = delete;
  TcpClient& operator=(const TcpClient&) = delete;
  bool connected() const { return fd_ >= 0; }

  bool send(std::string_view bytes) {
    while (!bytes.empty()) {
      const ssize_t n = ::send(fd_, bytes.data(), bytes.size(), MSG_NOSIGNAL);
      if (n < 0) return false;
      bytes.remove_prefix(static_cast<std::size_t>(n));
    }
    return true;
  }
  std::optional<json> read(std::chrono::milliseconds timeout = 5s) {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      if (auto nl = buf_.find('\n'); nl != std::string::npos) {
        std::string line = buf_.substr(0, nl);
        buf_.erase(0, nl + 1);
        return json::parse(line, nullptr, false);
      }
      if (eof_) return std::nullopt;
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
      if (left.count() <= 0) return std::nullopt;
      pollfd p{fd_, POLLIN, 0};
      if (::poll(&p, 1, static_cast<int>(left.count())) <= 0) continue;
      char chunk[65536];
      const ssize_t n = ::recv(fd_, chunk, sizeof chunk, 0);
      if (n <= 0) {
        eof_ = true;
        continue;
      }
      buf_.append(chunk, static_cast<std::size_t>(n));
    }
  }
  json call(const std::string& method, const json& params = json::object(), std::chrono::milliseconds timeout = 5s) {
    send(json{{"jsonrpc", "2.0"}, {"id", ++id_}, {"method", method}, {"params", params}}.dump() + "\n");
    return read(timeout).value_or(json());
  }
  bool waitClosed(std::chrono::milliseconds timeout = 5s) {
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    while (!eof_ && std::chrono::steady_clock::now() < deadline) read(20ms);
    return eof_;
  }

 private:
  int fd_;
  std::string buf_;
  bool eof_ = false;
  int id_ = 0;
};

// One HTTP/1.1 exchange on a fresh connection (Connection: close): status,
// headers (lower-case names) and body.
struct HttpReply {
  int status = 0;
  std::string head;  // status line and headers as received
  std::string body;
  std::string header(const std::string& name) const {
    std::string lower = head;
    for (auto& c : lower) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
    const auto at = lower.find("\r\n" + name + ":");
    if (at == std::string::npos) return {};
    const auto start = head.find_first_not_of(' ', at + 3 + name.size());
    return head.substr(start, head.find("\r\n", start) - start);
  }
};

inline HttpReply rawHttp(int port, const std::string& request, std::chrono::milliseconds timeout = 10s) {
  HttpReply r;
  const int fd = connectTcp(port);
  if (fd < 0) return r;
  std::string_view out = request;
  while (!out.empty()) {
    const ssize_t n = ::send(fd, out.data(), out.size(), MSG_NOSIGNAL);
    if (n <= 0) break;
    out.remove_prefix(static_cast<std::size_t>(n));
  }
  std::string in;
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
    if (left.count() <= 0) break;
    pollfd p{fd, POLLIN, 0};
    if (::poll(&p, 1, static_cast<int>(left.count())) <= 0) continue;
    char chunk[65536];
    const ssize_t n = ::recv(fd, chunk, sizeof chunk, 0);
    if (n <= 0) break;
    in.append(chunk, static_cast<std::size_t>(n));
  }
  ::close(fd);
  const auto end = in.find("\r\n\r\n");
  if (end == std::string::npos || in.size() < 12) return r;
  r.head = in.substr(0, end + 2);
  r.body = in.substr(end + 4);
  r.status = std::atoi(in.substr(9, 3).c_str());
  return r;
}

inline HttpReply httpGet(int port, const std::string& target, const std::string& extra_headers = {}) {
  return rawHttp(port, "GET " + target + " HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n" + extra_headers + "\r\n");
}

// A WebSocket client on /rpc. Every operation runs the io_context for at
// most its timeout.
class WsClient {
 public:
  explicit WsClient(int port, const std::string& bearer = {}) : ws_(io_) {
    namespace beast = boost::beast;
    boost::system::error_code ec;
    beast::get_lowest_layer(ws_).connect(
        boost::asio::ip::tcp::endpoint(boost::asio::ip::make_address("127.0.0.1"), static_cast<unsigned short>(port)),
        ec);
    if (ec) return;
    if (!bearer.empty())
      ws_.set_option(beast::websocket::stream_base::decorator(
          [bearer](beast::websocket::request_type& req) { req.set(beast::http::field::authorization, "Bearer " + bearer); }));
    ws_.read_message_max(64 << 20);
    ws_.auto_fragment(false);  // one message, one frame, as browsers send
    bool done = false;
    ws_.async_handshake(handshake_response_, "127.0.0.1", "/rpc", [&](const boost::system::error_code& e) {
      ec = e;
      done = true;
    });
    run(done, 5s);
    connected_ = done && !ec;
  }
  bool connected() const { return connected_; }
  int handshakeStatus() const { return static_cast<int>(handshake_response_.result_int()); }

  bool sendText(const std::string& text, std::chrono::milliseconds timeout = 10s) {
    bool done = false;
    boost::system::error_code ec;
    ws_.text(true);
    ws_.async_write(boost::asio::buffer(text), [&](const boost::system::error_code& e, std::size_t) {
      ec = e;
      done = true;
    });
    run(done, timeout);
    return done && !ec;
  }
  // nullopt on timeout or close (closeCode() then says why).
  std::optional<std::string> readText(std::chrono::milliseconds timeout = 5s) {
    if (closed_) return std::nullopt;
    if (!reading_) {
      reading_ = true;
      read_done_ = false;
      buffer_.clear();
      ws_.async_read(buffer_, [this](const boost::system::error_code& e, std::size_t) {
        read_ec_ = e;
        read_done_ = true;
      });
    }
    run(read_done_, timeout);
    if (!read_done_) return std::nullopt;
    reading_ = false;
    if (read_ec_) {
      closed_ = true;
      return std::nullopt;
    }
    return boost::beast::buffers_to_string(buffer_.data());
  }
  std::optional<json> read(std::chrono::milliseconds timeout = 5s) {
    auto t = readText(timeout);
    if (!t) return std::nullopt;
    return json::parse(*t, nullptr, false);
  }
  json call(const std::string& method, const json& params = json::object(), std::chrono::milliseconds timeout = 5s) {
    sendText(json{{"jsonrpc", "2.0"}, {"id", ++id_}, {"method", method}, {"params", params}}.dump());
    for (;;) {
      auto m = read(timeout);
      if (!m) return json();
      if (m->contains("id")) return *m;  // skip events
    }
  }
  bool closed() const { return closed_; }
  // The peer's close code once closed (1008 policy, 1009 too big), 0 if none.
  int closeCode() const { return static_cast<int>(ws_.reason().code); }

 private:
  void run(bool& done, std::chrono::milliseconds timeout) {
    io_.restart();
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    // One handler at a time: a read left pending must not hold up a write.
    while (!done && std::chrono::steady_clock::now() < deadline) {
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
      if (io_.run_one_for(left) == 0 && io_.stopped()) break;  // nothing left that could finish it
    }
  }

  boost::asio::io_context io_;
  boost::beast::websocket::stream<boost::beast::tcp_stream> ws_;
  boost::beast::websocket::response_type handshake_response_;
  boost::beast::flat_buffer buffer_;
  bool connected_ = false;
  bool reading_ = false;
  bool read_done_ = false;
  bool closed_ = false;
  boost::system::error_code read_ec_;
  int id_ = 0;
};

}  // namespace polarig::nettest
