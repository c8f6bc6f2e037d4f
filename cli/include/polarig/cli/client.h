// A blocking JSON-RPC 2.0 client for polarigd (PROTOCOL.md) over the Unix
// socket, TCP (both one JSON message per line) or a WebSocket (ws://, one
// message per text frame; Boost.Beast): requests matched to responses by id, event
// notifications that arrive in between set aside for nextEvent(). Every wait
// has a deadline, so a wedged or vanished daemon turns into a Timeout or
// Closed status instead of a hung operator console.
// Thread-safety: thread-bound (one Client per thread; the interrupt flag may
// be set from a signal handler).
#pragma once

#include <chrono>
#include <csignal>
#include <cstdint>
#include <deque>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>

namespace polarig::cli {

using Millis = std::chrono::milliseconds;

// How a client operation ended. Everything but kOk and kRpcError means the
// transport failed; the caller decides what that means for its exit code.
enum class ClientStatus {
  kOk,             // a result (or an event) is in hand
  kRpcError,       // the daemon answered with a JSON-RPC error object
  kConnectFailed,  // no socket, nobody listening, permission denied, bad path
  kTimeout,        // the deadline passed first
  kClosed,         // the daemon closed the connection (or was never connected)
  kIoError,        // read/write failed for another reason
  kProtocolError,  // the daemon sent something that is not JSON-RPC
  kInterrupted,    // the interrupt flag was raised (Ctrl-C)
};

const char* toString(ClientStatus s);

// A JSON-RPC error object as the daemon sent it.
struct RpcError {
  int code = 0;
  std::string message;
  nlohmann::json data;  // null when absent

  // data.reason, the stable slug, or "" when the daemon gave none.
  std::string reason() const;
};

// The outcome of call(): exactly one of result / error / detail is meaningful,
// chosen by status.
struct CallResult {
  ClientStatus status = ClientStatus::kClosed;
  nlohmann::json result;  // kOk
  RpcError error;         // kRpcError
  std::string detail;     // transport failures: what happened, for the operator

  bool ok() const { return status == ClientStatus::kOk; }
};

// The outcome of nextEvent(): params is the notification's params object
// ({seq, time, type, ...}) when status is kOk.
struct EventResult {
  ClientStatus status = ClientStatus::kClosed;
  nlohmann::json params;
  std::string detail;

  bool ok() const { return status == ClientStatus::kOk; }
};

// Where the daemon is: a Unix socket path, tcp://HOST:PORT or
// ws://HOST:PORT[/PATH] (PATH default /rpc).
struct Endpoint {
  enum class Kind { kUnix, kTcp, kWebSocket };
  Kind kind = Kind::kUnix;
  std::string path;  // kUnix: the socket; kWebSocket: the HTTP target
  std::string host;
  int port = 0;
  bool network() const { return kind != Kind::kUnix; }
  std::string describe() const;  // as the user wrote it, for messages
};
// nullopt and `error` set when `url` is neither a path nor one of the forms above.
std::optional<Endpoint> parseEndpoint(const std::string& url, std::string& error);

class Client {
 public:
  // Lines longer than this are refused as a protocol error; far above
  // anything the daemon sends (its own request limit is 1 MiB), but bounded
  // so a confused peer cannot make us buffer without end.
  static constexpr std::size_t kMaxLineBytes = 64u << 20;

  Client();  // out of line: WebSocket is complete only in client.cpp
  ~Client();
  Client(Client&& other) noexcept;
  Client& operator=(Client&& other) noexcept;
  Client(const Client&) = delete;
  Client& operator=(const Client&) = delete;

  // Connects to the Unix socket at `path` within `timeout`. On failure the
  // CallResult says why (kConnectFailed or kTimeout) in detail.
  CallResult connect(const std::string& path, Millis timeout);
  // Any endpoint; a network one still needs auth.login (login()).
  CallResult connect(const Endpoint& endpoint, Millis timeout);
  // auth.login {token}: kOk with result {role}, or the daemon's -32005.
  CallResult login(const std::string& token, Millis timeout);
  bool connected() const { return fd_ >= 0 || ws_ != nullptr; }
  void close();
  const std::string& socketPath() const { return path_; }

  // Sends one request and waits up to `timeout` for its response. Event
  // notifications that arrive meanwhile are queued for nextEvent(); responses
  // to earlier calls that timed out are discarded.
  CallResult call(const std::string& method, const nlohmann::json& params, Millis timeout);

  // The next event notification, queued or read within `timeout`. A zero
  // timeout only drains what is already buffered or readable now.
  EventResult nextEvent(Millis timeout);
  std::size_t queuedEvents() const { return events_.size(); }

  // While *flag is non-zero every wait returns kInterrupted. Set from a SIGINT
  // handler; waits re-check it at least every kInterruptPoll.
  void setInterruptFlag(const volatile std::sig_atomic_t* flag) { interrupt_ = flag; }
  static constexpr Millis kInterruptPoll{100};

 private:
  using Clock = std::chrono::steady_clock;

  enum class ReadStatus { kLine, kTimeout, kClosed, kIoError, kTooLong, kInterrupted };

  bool interrupted() const { return interrupt_ != nullptr && *interrupt_ != 0; }
  // Waits for `events` on the socket until the deadline, in slices so the
  // interrupt flag is noticed. Returns the poll revents, 0 on timeout, -1 on
  // interrupt or error (errno_ tells which).
  int waitFd(short events, Clock::time_point deadline);
  CallResult writeAll(const std::string& bytes, Clock::time_point deadline);
  ReadStatus readLine(std::string& line, Clock::time_point deadline);
  // Files one incoming message: an event goes to events_, a response is
  // returned through `response` (true when it was one).
  bool classify(nlohmann::json&& msg, nlohmann::json& response);
  CallResult failure(ClientStatus s, std::string detail) const;

  struct WebSocket;  // client.cpp: Beast, kept out of this header
  CallResult connectTcp(const Endpoint& e, Millis timeout);
  CallResult connectWebSocket(const Endpoint& e, Millis timeout);

  int fd_ = -1;
  std::unique_ptr<WebSocket> ws_;
  std::string path_;
  std::string buffer_;  // bytes received, not yet split into lines
  std::deque<nlohmann::json> events_;
  std::uint64_t next_id_ = 1;
  const volatile std::sig_atomic_t* interrupt_ = nullptr;
  bool interrupted_wait_ = false;
};

}  // namespace polarig::cli
