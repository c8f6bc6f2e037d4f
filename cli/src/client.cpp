#include "polarig/cli/client.h"

#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <climits>
#include <cstring>
#include <thread>
#include <utility>

#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wnull-dereference"
#include <boost/asio.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/websocket.hpp>
#pragma GCC diagnostic pop

namespace polarig::cli {

namespace beast = boost::beast;
namespace asio = boost::asio;

// The WebSocket link: Beast's stream on a private io_context, every
// operation run in slices against its deadline and the interrupt flag.
struct Client::WebSocket {
  asio::io_context io;
  beast::websocket::stream<beast::tcp_stream> ws{io};
  beast::flat_buffer buffer;
  bool reading = false;    // an async_read is pending (it survives a timed-out wait)
  bool read_done = false;
  boost::system::error_code read_ec;

  // 1 done, 0 deadline, -1 interrupted.
  template <typename Interrupted>
  int runUntil(const bool& done, std::chrono::steady_clock::time_point deadline, Interrupted interrupted) {
    while (!done) {
      if (interrupted()) return -1;
      const auto now = std::chrono::steady_clock::now();
      if (now >= deadline) return 0;
      if (io.stopped()) io.restart();
      io.run_one_for(std::min<std::chrono::steady_clock::duration>(deadline - now, Client::kInterruptPoll));
    }
    return 1;
  }
};

namespace {

std::string errnoText(int err) { return std::strerror(err); }

}  // namespace

const char* toString(ClientStatus s) {
  switch (s) {
    case ClientStatus::kOk:
      return "ok";
    case ClientStatus::kRpcError:
      return "rpc_error";
    case ClientStatus::kConnectFailed:
      return "connect_failed";
    case ClientStatus::kTimeout:
      return "timeout";
    case ClientStatus::kClosed:
      return "closed";
    case ClientStatus::kIoError:
      return "io_error";
    case ClientStatus::kProtocolError:
      return "protocol_error";
    case ClientStatus::kInterrupted:
      return "interrupted";
  }
  return "unknown";
}

std::string RpcError::reason() const {
  if (data.is_object()) {
    auto it = data.find("reason");
    if (it != data.end() && it->is_string()) return it->get<std::string>();
  }
  return {};
}

Client::Client() = default;
Client::~Client() { close(); }

Client::Client(Client&& other) noexcept { *this = std::move(other); }

Client& Client::operator=(Client&& other) noexcept {
  if (this != &other) {
    close();
    fd_ = std::exchange(other.fd_, -1);
    ws_ = std::move(other.ws_);
    path_ = std::move(other.path_);
    buffer_ = std::move(other.buffer_);
    events_ = std::move(other.events_);
    next_id_ = other.next_id_;
    interrupt_ = other.interrupt_;
  }
  return *this;
}

void Client::close() {
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
  ws_.reset();  // closes its socket
  buffer_.clear();
}

CallResult Client::failure(ClientStatus s, std::string detail) const {
  CallResult r;
  r.status = s;
  r.detail = std::move(detail);
  return r;
}

int Client::waitFd(short events, Clock::time_point deadline) {
  interrupted_wait_ = false;
  pollfd pfd{};
  pfd.fd = fd_;
  pfd.events = events;
  for (;;) {
    if (interrupted()) {
      interrupted_wait_ = true;
      return -1;
    }
    const auto now = Clock::now();
    int ms = 0;
    if (deadline > now) {
      // Round up so a sub-millisecond remainder does not spin on poll(0).
      auto left = std::chrono::ceil<Millis>(deadline - now);
      if (interrupt_ != nullptr) left = std::min(left, kInterruptPoll);
      ms = static_cast<int>(std::min<Millis::rep>(left.count(), INT_MAX));
    }
    const int rc = ::poll(&pfd, 1, ms);
    if (rc > 0) return pfd.revents;
    if (rc < 0 && errno != EINTR) return -1;
    // A zero timeout polls exactly once: the caller only wants what is ready.
    if (rc == 0 && Clock::now() >= deadline) return 0;
  }
}

CallResult Client::connect(const std::string& path, Millis timeout) {
  close();
  path_ = path;
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  if (path.empty() || path.size() >= sizeof(addr.sun_path))
    return failure(ClientStatus::kConnectFailed,
                   path.empty() ? "empty socket path" : "socket path too long for a Unix socket");
  std::memcpy(addr.sun_path, path.data(), path.size());

  // Non-blocking from the start: every later read and write waits in poll()
  // against a deadline, never in the kernel.
  fd_ = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
  if (fd_ < 0) return failure(ClientStatus::kConnectFailed, "socket(): " + errnoText(errno));

  const auto deadline = Clock::now() + timeout;
  for (;;) {
    if (::connect(fd_, reinterpret_cast<const sockaddr*>(&addr), sizeof(addr)) == 0) break;
    const int err = errno;
    if (err == EINTR) continue;
    if (err == EAGAIN) {
      // Unix sockets say EAGAIN when the listener's backlog is full: a live
      // but busy daemon. Retry until the deadline rather than give up.
      if (Clock::now() >= deadline) {
        close();
        return failure(ClientStatus::kTimeout, "the daemon did not accept the connection in time");
      }
      std::this_thread::sleep_for(Millis(10));
      continue;
    }
    if (err == EINPROGRESS) {
      const int rev = waitFd(POLLOUT, deadline);
      if (rev <= 0) {
        const bool intr = interrupted_wait_;
        close();
        return failure(intr ? ClientStatus::kInterrupted : ClientStatus::kTimeout,
                       "the daemon did not accept the connection in time");
      }
      int soerr = 0;
      socklen_t len = sizeof(soerr);
      ::getsockopt(fd_, SOL_SOCKET, SO_ERROR, &soerr, &len);
      if (soerr == 0) break;
      close();
      return failure(ClientStatus::kConnectFailed, errnoText(soerr));
    }
    close();
    return failure(ClientStatus::kConnectFailed, errnoText(err));
  }
  CallResult ok;
  ok.status = ClientStatus::kOk;
  return ok;
}

CallResult Client::writeAll(const std::string& bytes, Clock::time_point deadline) {
  if (ws_) {
    std::string_view message = bytes;
    if (!message.empty() && message.back() == '\n') message.remove_suffix(1);  // the frame is the message
    bool done = false;
    boost::system::error_code ec;
    ws_->ws.text(true);
    ws_->ws.async_write(asio::buffer(message.data(), message.size()),
                        [&](const boost::system::error_code& e, std::size_t) {
                          ec = e;
                          done = true;
                        });
    const int rc = ws_->runUntil(done, deadline, [this] { return interrupted(); });
    if (rc <= 0) {
      close();  // a half-written frame leaves the stream unusable
      return rc < 0 ? failure(ClientStatus::kInterrupted, "interrupted")
                    : failure(ClientStatus::kTimeout, "timed out sending the request");
    }
    if (ec) {
      close();
      return failure(ClientStatus::kClosed, "the daemon closed the connection (" + ec.message() + ")");
    }
    CallResult ok;
    ok.status = ClientStatus::kOk;
    return ok;
  }
  std::size_t off = 0;
  while (off < bytes.size()) {
    const ssize_t n = ::send(fd_, bytes.data() + off, bytes.size() - off, MSG_NOSIGNAL);
    if (n > 0) {
      off += static_cast<std::size_t>(n);
      continue;
    }
    const int err = errno;
    if (err == EINTR) continue;
    if (err == EAGAIN || err == EWOULDBLOCK) {
      const int rev = waitFd(POLLOUT, deadline);
      if (rev == 0) return failure(ClientStatus::kTimeout, "timed out sending the request");
      if (rev < 0)
        return interrupted_wait_ ? failure(ClientStatus::kInterrupted, "interrupted")
                                 : failure(ClientStatus::kIoError, errnoText(errno));
      continue;
    }
    if (err == EPIPE || err == ECONNRESET) {
      close();
      return failure(ClientStatus::kClosed, "the daemon closed the connection");
    }
    return failure(ClientStatus::kIoError, "send(): " + errnoText(err));
  }
  CallResult ok;
  ok.status = ClientStatus::kOk;
  return ok;
}

Client::ReadStatus Client::readLine(std::string& line, Clock::time_point deadline) {
  if (ws_) {
    WebSocket& w = *ws_;
    if (!w.reading) {
      w.reading = true;
      w.read_done = false;
      w.buffer.clear();
      w.ws.async_read(w.buffer, [&w](const boost::system::error_code& e, std::size_t) {
        w.read_ec = e;
        w.read_done = true;
      });
    }
    const int rc = w.runUntil(w.read_done, deadline, [this] { return interrupted(); });
    if (rc == 0) return ReadStatus::kTimeout;
    if (rc < 0) {
      interrupted_wait_ = true;
      return ReadStatus::kInterrupted;
    }
    w.reading = false;
    if (w.read_ec == beast::websocket::error::message_too_big) return ReadStatus::kTooLong;
    if (w.read_ec) return ReadStatus::kClosed;
    line = beast::buffers_to_string(w.buffer.data());
    return ReadStatus::kLine;
  }
  for (;;) {
    const auto nl = buffer_.find('\n');
    if (nl != std::string::npos) {
      line.assign(buffer_, 0, nl);
      buffer_.erase(0, nl + 1);
      if (!line.empty() && line.back() == '\r') line.pop_back();
      return ReadStatus::kLine;
    }
    if (buffer_.size() > kMaxLineBytes) return ReadStatus::kTooLong;
    if (fd_ < 0) return ReadStatus::kClosed;
    const int rev = waitFd(POLLIN, deadline);
    if (rev == 0) return ReadStatus::kTimeout;
    if (rev < 0) return interrupted_wait_ ? ReadStatus::kInterrupted : ReadStatus::kIoError;
    char chunk[65536];
    const ssize_t n = ::recv(fd_, chunk, sizeof(chunk), 0);
    if (n > 0) {
      buffer_.append(chunk, static_cast<std::size_t>(n));
      continue;
    }
    if (n == 0) return ReadStatus::kClosed;
    const int err = errno;
    if (err == EINTR || err == EAGAIN || err == EWOULDBLOCK) continue;
    if (err == ECONNRESET) return ReadStatus::kClosed;
    return ReadStatus::kIoError;
  }
}

bool Client::classify(nlohmann::json&& msg, nlohmann::json& response) {
  if (msg.is_array()) {
    // We never send batches, but tolerate a peer that wraps messages in one.
    bool got = false;
    for (auto& m : msg) got = classify(std::move(m), response) || got;
    return got;
  }
  if (!msg.is_object()) return false;
  auto method = msg.find("method");
  if (method != msg.end()) {
    // Only "event" notifications are defined; other notifications and any
    // request from the daemon are not for us and are dropped.
    if (method->is_string() && *method == "event" && !msg.contains("id")) {
      auto params = msg.find("params");
      events_.push_back(params != msg.end() ? std::move(*params) : nlohmann::json::object());
    }
    return false;
  }
  if (msg.contains("result") || msg.contains("error")) {
    response = std::move(msg);
    return true;
  }
  return false;
}

CallResult Client::call(const std::string& method, const nlohmann::json& params, Millis timeout) {
  if (!connected()) return failure(ClientStatus::kClosed, "not connected");
  const auto deadline = Clock::now() + timeout;
  const std::uint64_t id = next_id_++;
  nlohmann::json req = {{"jsonrpc", "2.0"},
                        {"id", id},
                        {"method", method},
                        {"params", params.is_null() ? nlohmann::json::object() : params}};
  // replace: a stray invalid UTF-8 byte in an argument must not throw here;
  // the daemon then rejects the name with a proper error.
  std::string wire = req.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
  wire += '\n';
  if (CallResult w = writeAll(wire, deadline); !w.ok()) return w;

  for (;;) {
    std::string line;
    switch (readLine(line, deadline)) {
      case ReadStatus::kLine:
        break;
      case ReadStatus::kTimeout:
        return failure(ClientStatus::kTimeout, "no answer to " + method + " in time");
      case ReadStatus::kClosed:
        close();
        return failure(ClientStatus::kClosed, "the daemon closed the connection during " + method);
      case ReadStatus::kIoError:
        return failure(ClientStatus::kIoError, "read failed: " + errnoText(errno));
      case ReadStatus::kTooLong:
        return failure(ClientStatus::kProtocolError, "the daemon sent an oversized line");
      case ReadStatus::kInterrupted:
        return failure(ClientStatus::kInterrupted, "interrupted");
    }
    if (line.empty()) continue;
    nlohmann::json msg = nlohmann::json::parse(line, nullptr, false);
    if (msg.is_discarded())
      return failure(ClientStatus::kProtocolError, "the daemon sent a line that is not JSON");
    nlohmann::json resp;
    if (!classify(std::move(msg), resp)) continue;
    const auto rid = resp.find("id");
    const bool ours =
        rid != resp.end() && rid->is_number_unsigned() && rid->get<std::uint64_t>() == id;
    // id null means the daemon could not read the request's id; with one
    // request in flight at a time that request was ours.
    const bool unreadable = (rid == resp.end() || rid->is_null()) && resp.contains("error");
    if (!ours && !unreadable) continue;  // a late answer to a call that timed out

    CallResult r;
    if (auto e = resp.find("error"); e != resp.end()) {
      r.status = ClientStatus::kRpcError;
      if (e->is_object()) {
        r.error.code = e->value("code", 0);
        r.error.message = e->value("message", std::string("error without a message"));
        if (auto d = e->find("data"); d != e->end()) r.error.data = *d;
      } else {
        r.error.message = e->dump();
      }
      return r;
    }
    r.status = ClientStatus::kOk;
    r.result = std::move(resp["result"]);
    return r;
  }
}

EventResult Client::nextEvent(Millis timeout) {
  EventResult r;
  const auto deadline = Clock::now() + timeout;
  for (;;) {
    if (!events_.empty()) {
      r.status = ClientStatus::kOk;
      r.params = std::move(events_.front());
      events_.pop_front();
      return r;
    }
    std::string line;
    switch (readLine(line, deadline)) {
      case ReadStatus::kLine:
        break;
      case ReadStatus::kTimeout:
        r.status = ClientStatus::kTimeout;
        return r;
      case ReadStatus::kClosed:
        close();
        r.status = ClientStatus::kClosed;
        r.detail = "the daemon closed the connection";
        return r;
      case ReadStatus::kIoError:
        r.status = ClientStatus::kIoError;
        r.detail = "read failed: " + errnoText(errno);
        return r;
      case ReadStatus::kTooLong:
        r.status = ClientStatus::kProtocolError;
        r.detail = "the daemon sent an oversized line";
        return r;
      case ReadStatus::kInterrupted:
        r.status = ClientStatus::kInterrupted;
        return r;
    }
    if (line.empty()) continue;
    nlohmann::json msg = nlohmann::json::parse(line, nullptr, false);
    if (msg.is_discarded()) {
      r.status = ClientStatus::kProtocolError;
      r.detail = "the daemon sent a line that is not JSON";
      return r;
    }
    nlohmann::json ignored;  // a late response: its call has given up already
    classify(std::move(msg), ignored);
  }
}

}  // namespace polarig::cli

namespace polarig::cli {

std::string Endpoint::describe() const {
  switch (kind) {
    case Kind::kUnix: return path;
    case Kind::kTcp: return "tcp://" + host + ":" + std::to_string(port);
    case Kind::kWebSocket: return "ws://" + host + ":" + std::to_string(port) + path;
  }
  return path;
}

std::optional<Endpoint> parseEndpoint(const std::string& url, std::string& error) {
  Endpoint e;
  std::string rest;
  if (url.rfind("tcp://", 0) == 0) {
    e.kind = Endpoint::Kind::kTcp;
    rest = url.substr(6);
  } else if (url.rfind("ws://", 0) == 0) {
    e.kind = Endpoint::Kind::kWebSocket;
    rest = url.substr(5);
  } else if (url.rfind("unix:", 0) == 0) {
    e.path = url.substr(5);
    return e;
  } else if (url.find("://") != std::string::npos) {
    error = "\"" + url + "\" is not tcp://HOST:PORT, ws://HOST:PORT or a socket path (wss:// is not supported)";
    return std::nullopt;
  } else {
    e.path = url;
    return e;
  }
  const auto slash = rest.find('/');
  std::string hostport = rest.substr(0, slash);
  if (e.kind == Endpoint::Kind::kWebSocket) e.path = slash == std::string::npos ? "/rpc" : rest.substr(slash);
  else if (slash != std::string::npos && slash + 1 != rest.size()) {
    error = "\"" + url + "\": tcp:// takes no path";
    return std::nullopt;
  }
  std::string port;
  if (!hostport.empty() && hostport.front() == '[') {
    const auto close = hostport.find(']');
    if (close == std::string::npos || close + 1 >= hostport.size() || hostport[close + 1] != ':') {
      error = "\"" + url + "\": expected [IPv6]:PORT";
      return std::nullopt;
    }
    e.host = hostport.substr(1, close - 1);
    port = hostport.substr(close + 2);
  } else {
    const auto colon = hostport.rfind(':');
    if (colon == std::string::npos) {
      error = "\"" + url + "\" has no :PORT";
      return std::nullopt;
    }
    e.host = hostport.substr(0, colon);
    port = hostport.substr(colon + 1);
  }
  if (e.host.empty() || port.empty() || port.size() > 5 || port.find_first_not_of("0123456789") != std::string::npos ||
      std::stoi(port) < 1 || std::stoi(port) > 65535) {
    error = "\"" + url + "\" needs a host and a port from 1 to 65535";
    return std::nullopt;
  }
  e.port = std::stoi(port);
  return e;
}

CallResult Client::connect(const Endpoint& endpoint, Millis timeout) {
  switch (endpoint.kind) {
    case Endpoint::Kind::kUnix: return connect(endpoint.path, timeout);
    case Endpoint::Kind::kTcp: return connectTcp(endpoint, timeout);
    case Endpoint::Kind::kWebSocket: return connectWebSocket(endpoint, timeout);
  }
  return failure(ClientStatus::kConnectFailed, "unknown endpoint");
}

CallResult Client::connectTcp(const Endpoint& e, Millis timeout) {
  close();
  path_ = e.describe();
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  hints.ai_flags = AI_NUMERICSERV;
  addrinfo* found = nullptr;
  const std::string port = std::to_string(e.port);
  if (const int rc = ::getaddrinfo(e.host.c_str(), port.c_str(), &hints, &found); rc != 0)
    return failure(ClientStatus::kConnectFailed, "cannot resolve " + e.host + ": " + ::gai_strerror(rc));
  const auto deadline = Clock::now() + timeout;
  std::string last = "no address";
  for (addrinfo* a = found; a; a = a->ai_next) {
    fd_ = ::socket(a->ai_family, SOCK_STREAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
    if (fd_ < 0) continue;
    if (::connect(fd_, a->ai_addr, a->ai_addrlen) == 0 || errno == EINPROGRESS) {
      const int rev = ::connect(fd_, a->ai_addr, a->ai_addrlen) == 0 ? POLLOUT : waitFd(POLLOUT, deadline);
      int soerr = 0;
      socklen_t len = sizeof(soerr);
      if (rev > 0) ::getsockopt(fd_, SOL_SOCKET, SO_ERROR, &soerr, &len);
      if (rev > 0 && (soerr == 0 || soerr == EISCONN)) {
        ::freeaddrinfo(found);
        const int one = 1;
        ::setsockopt(fd_, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
        CallResult ok;
        ok.status = ClientStatus::kOk;
        return ok;
      }
      const bool intr = interrupted_wait_;
      last = rev == 0 ? "timed out" : rev < 0 ? (intr ? "interrupted" : errnoText(errno)) : errnoText(soerr);
      if (intr) {
        ::freeaddrinfo(found);
        close();
        return failure(ClientStatus::kInterrupted, "interrupted");
      }
    } else {
      last = errnoText(errno);
    }
    ::close(fd_);
    fd_ = -1;
  }
  ::freeaddrinfo(found);
  return failure(last == "timed out" ? ClientStatus::kTimeout : ClientStatus::kConnectFailed, last);
}

CallResult Client::connectWebSocket(const Endpoint& e, Millis timeout) {
  close();
  path_ = e.describe();
  const auto deadline = Clock::now() + timeout;
  auto w = std::make_unique<WebSocket>();
  boost::system::error_code ec;
  asio::ip::tcp::resolver resolver(w->io);
  const auto results = resolver.resolve(e.host, std::to_string(e.port), ec);
  if (ec) return failure(ClientStatus::kConnectFailed, "cannot resolve " + e.host + ": " + ec.message());
  bool done = false;
  beast::get_lowest_layer(w->ws).async_connect(results, [&](const boost::system::error_code& err,
                                                            const asio::ip::tcp::endpoint&) {
    ec = err;
    done = true;
  });
  int rc = w->runUntil(done, deadline, [this] { return interrupted(); });
  if (rc < 0) return failure(ClientStatus::kInterrupted, "interrupted");
  if (rc == 0) return failure(ClientStatus::kTimeout, "the daemon did not accept the connection in time");
  if (ec) return failure(ClientStatus::kConnectFailed, ec.message());
  beast::get_lowest_layer(w->ws).socket().set_option(asio::ip::tcp::no_delay(true), ec);
  w->ws.read_message_max(kMaxLineBytes);
  w->ws.auto_fragment(false);
  beast::websocket::response_type response;
  done = false;
  w->ws.async_handshake(response, e.host + ":" + std::to_string(e.port), e.path,
                        [&](const boost::system::error_code& err) {
                          ec = err;
                          done = true;
                        });
  rc = w->runUntil(done, deadline, [this] { return interrupted(); });
  if (rc < 0) return failure(ClientStatus::kInterrupted, "interrupted");
  if (rc == 0) return failure(ClientStatus::kTimeout, "no WebSocket handshake in time");
  if (ec)
    return failure(response.result_int() ? ClientStatus::kProtocolError : ClientStatus::kConnectFailed,
                   response.result_int() ? "the WebSocket upgrade was answered HTTP " +
                                               std::to_string(response.result_int()) + " " +
                                               std::string(response.reason())
                                         : ec.message());
  ws_ = std::move(w);
  CallResult ok;
  ok.status = ClientStatus::kOk;
  return ok;
}

CallResult Client::login(const std::string& token, Millis timeout) {
  return call("auth.login", {{"token", token}}, timeout);
}

}  // namespace polarig::cli
