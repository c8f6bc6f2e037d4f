#include "polarig/cli/client.h"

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

namespace polarig::cli {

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

Client::~Client() { close(); }

Client::Client(Client&& other) noexcept { *this = std::move(other); }

Client& Client::operator=(Client&& other) noexcept {
  if (this != &other) {
    close();
    fd_ = std::exchange(other.fd_, -1);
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
  if (fd_ < 0) return failure(ClientStatus::kClosed, "not connected");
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
