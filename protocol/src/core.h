// The server's insides (internal): Core owns the I/O thread, the listeners,
// the method table and the event fan-out; Connection is one JSON-RPC client
// on any transport. Transports (stream_connection.cpp: Unix socket and TCP,
// one message per line; http.cpp: WebSocket, one message per text frame)
// implement only Connection's four transport hooks, so dispatch, roles, the
// lock check, event buffers and the slow-client rules exist once.
// Thread-safety: thread-bound (the I/O thread) unless a member says otherwise.
#pragma once

#include <atomic>
#include <chrono>
#include <cstdint>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <thread>
#include <unordered_map>
#include <vector>

// GCC 12 reports a false "potential null pointer dereference" inside asio's
// scheduler once it is inlined here (-Wnull-dereference is a middle-end
// warning, so SYSTEM include does not silence it). Scoped to asio only.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wnull-dereference"
#include <boost/asio.hpp>
#pragma GCC diagnostic pop
#include <nlohmann/json.hpp>

#include "polarig/common/pi_mutex.h"
#include "polarig/protocol/server.h"

namespace polarig::protocol::detail {

namespace asio = boost::asio;
using error_code = boost::system::error_code;
using json = nlohmann::json;

constexpr std::string_view kSubscribe = "events.subscribe";
constexpr std::string_view kUnsubscribe = "events.unsubscribe";
constexpr std::string_view kLogin = "auth.login";
constexpr std::string_view kConnections = "rig.connections";
constexpr std::string_view kHistory = "events.history";

// A connection closed for a bad message gets this long to read its last
// error before the socket is closed anyway.
constexpr auto kCloseGrace = std::chrono::seconds(2);

class Core;
class Connection;

std::int64_t monotonicNs();

// One listening endpoint and its connection count (max_connections each).
struct Listener {
  std::string name;     // "unix", "tcp", "http"
  std::string address;  // as bound
  std::size_t open = 0;
  std::uint64_t refused = 0;
};

// Holds one of a listener's slots while its connection (or HTTP session,
// then its WebSocket) lives.
class ListenerSlot {
 public:
  explicit ListenerSlot(Listener& l) : listener_(l) { ++listener_.open; }
  ~ListenerSlot() { --listener_.open; }
  ListenerSlot(const ListenerSlot&) = delete;
  ListenerSlot& operator=(const ListenerSlot&) = delete;
  const Listener& listener() const { return listener_; }

 private:
  Listener& listener_;
};

struct QueuedEvent {
  std::uint64_t seq = 0;
  std::shared_ptr<const std::string> line;  // built once, shared by every subscriber
};

// Event state of one subscribed connection, shared between publish() (any
// thread) and its connection (I/O thread). Guarded by Core::events_mutex_.
struct Subscription {
  std::vector<std::string> topics;  // prefixes; "" matches everything
  std::deque<QueuedEvent> queue;    // at most options.event_buffer
  std::uint64_t dropped = 0;        // since the last events.dropped was sent
  std::uint64_t last_dropped_seq = 0;
  bool wake_pending = false;  // a flush() is coming that will take the queue
  std::weak_ptr<Connection> owner;

  bool matches(const std::string& type) const {
    for (const auto& t : topics)
      if (type.starts_with(t)) return true;
    return false;
  }
};

// Where answers go: a lone request's response, or one slot of a batch.
class ResponseSink {
 public:
  virtual ~ResponseSink() = default;
  // nullopt: the slot was a notification and has nothing to say.
  virtual void deliver(std::size_t slot, std::optional<json> response) = 0;
};

// One JSON-RPC client on any transport. The transport feeds it whole
// messages (handleMessage) and writes what flush() hands it.
class Connection : public std::enable_shared_from_this<Connection> {
 public:
  Connection(Core& core, std::uint64_t id, std::shared_ptr<ListenerSlot> slot, Role role, std::string peer);
  virtual ~Connection() = default;

  void start();  // arms the login timer, then starts the transport
  void sendResponse(std::string line);
  void flush();
  void close(std::string_view why);
  bool closed() const { return closed_; }
  std::uint64_t id() const { return id_; }
  json describe() const;  // for rig.connections

 protected:
  // ---- transport hooks ----
  virtual void startTransport() = 0;
  // Consume buffered input / read more, unless inputBlocked().
  virtual void pumpInput() = 0;
  // Writes these messages (each ends in '\n') in order, then calls
  // onWritten() once. Only one write is ever outstanding.
  virtual void writeMessages(const std::vector<std::string_view>& messages) = 0;
  virtual void closeTransport() = 0;
  virtual const char* transportName() const = 0;

  bool inputBlocked() const {
    return closed_ || closing_ || login_wait_ ||
           pending_bytes_ > maxPendingBytes() / 2;
  }
  void handleMessage(std::string_view text);  // one line or one frame
  void onWritten(const error_code& ec);
  void refuseTooLarge();  // -32600 message_too_large, then closeAfterFlush()
  void closeAfterFlush();
  std::size_t maxMessageBytes() const;
  std::size_t maxPendingBytes() const;

  Core& core_;
  const std::uint64_t id_;
  bool closing_ = false;  // write what is queued, then close
  bool closed_ = false;

 private:
  void dispatch(const json& msg, const std::shared_ptr<ResponseSink>& sink, std::size_t slot, bool in_batch);
  void login(const json& id, bool has_id, const json& params, const std::shared_ptr<ResponseSink>& sink,
             std::size_t slot, bool in_batch);
  json subscribe(const json& params);
  json unsubscribe(const json& params);
  void dropSubscription();

  std::shared_ptr<ListenerSlot> slot_;
  Role role_;
  const std::string peer_;
  const std::chrono::steady_clock::time_point opened_ = std::chrono::steady_clock::now();
  int login_failures_ = 0;
  bool login_wait_ = false;  // a failed login's answer is being held back

  std::shared_ptr<ResponseSink> single_sink_;
  std::shared_ptr<Subscription> subscription_;

  std::deque<std::string> responses_;
  std::size_t pending_bytes_ = 0;  // responses queued or being written
  bool writing_ = false;
  std::vector<std::string> inflight_responses_;
  std::size_t inflight_response_bytes_ = 0;
  std::string inflight_notice_;
  std::vector<std::shared_ptr<const std::string>> inflight_events_;
  std::vector<std::string_view> out_;
  asio::steady_timer close_timer_;
  asio::steady_timer login_timer_;
};

// Everything the server is; Server::Impl is this.
class Core : public std::enable_shared_from_this<Core> {
 public:
  explicit Core(ServerOptions options);

  Status listen();
  void start();
  void stop();
  std::uint64_t publish(const std::string& type, json fields);

  void connectionClosed(std::uint64_t id);
  // Registers a connection made by a transport and starts it.
  void adopt(const std::shared_ptr<Connection>& conn);
  std::uint64_t nextConnectionId() { return next_connection_++; }

  // Failed logins from a peer address within the window, this one included.
  int noteLoginFailure(const std::string& peer);
  std::chrono::milliseconds loginDelay(int failures) const;

  struct Method {
    std::shared_ptr<const Handler> handler;
    Access access = Access::kRead;
  };
  std::optional<Method> findMethod(const std::string& name) const {
    std::lock_guard lock(methods_mutex_);
    auto it = methods_.find(name);
    if (it == methods_.end()) return std::nullopt;
    return it->second;
  }
  json connectionList() const;
  // The token's role under the current tokens (re-read first if the tokens
  // file changed). Any thread.
  std::optional<Role> checkToken(std::string_view token);
  // events.history {after_seq?, limit?, topics?}; {"error": ...} on bad params.
  json history(const json& params);

  ServerOptions options_;
  // Before io_: handlers still queued when io_ is destroyed may hold slots.
  Listener unix_listener_{"unix", {}, 0, 0};
  Listener tcp_listener_{"tcp", {}, 0, 0};
  Listener http_listener_{"http", {}, 0, 0};
  asio::io_context io_;
  std::optional<asio::executor_work_guard<asio::io_context::executor_type>> work_;
  std::thread thread_;
  std::mutex lifecycle_mutex_;  // start() / stop()
  bool stopped_ = false;

  // The Unix socket.
  std::optional<asio::local::stream_protocol::acceptor> unix_acceptor_;
  bool bound_ = false;
  ino_t socket_ino_ = 0;  // to unlink only the file we created
  dev_t socket_dev_ = 0;
  // TCP (lines) and HTTP (Beast).
  std::optional<asio::ip::tcp::acceptor> tcp_acceptor_;
  std::optional<asio::ip::tcp::acceptor> http_acceptor_;
  std::string tcp_address_, http_address_;  // set by listen(), read-only after
  asio::steady_timer accept_retry_;
  // /files and / work: stat, read, previews; never on the I/O thread.
  std::optional<asio::thread_pool> file_pool_;
  std::atomic<std::size_t> file_jobs_{0};

  mutable std::mutex methods_mutex_;
  std::unordered_map<std::string, Method> methods_;
  LockCheck lock_check_;                            // set before start()
  std::function<void(std::uint64_t)> on_disconnect_;  // set before start()

  // I/O thread only.
  std::map<std::uint64_t, std::shared_ptr<Connection>> connections_;
  std::uint64_t next_connection_ = 1;
  struct PeerFailures {
    int count = 0;
    std::chrono::steady_clock::time_point last;
  };
  std::unordered_map<std::string, PeerFailures> login_failures_;  // at most kMaxTrackedPeers

  std::atomic<std::size_t> connection_count_{0};
  PiMutex events_mutex_;  // seq_, subscriptions_ and every Subscription; the take thread publishes too
  std::uint64_t seq_ = 0;
  std::vector<std::shared_ptr<Subscription>> subscriptions_;
  // The last options.event_history events' params (seq, time, type, fields),
  // oldest first, for events.history: a page that connects mid-session.
  std::deque<std::shared_ptr<const json>> history_;
  // Random per daemon start: seq restarts at 1 with a new run, so a client
  // holding an after_seq learns it belongs to another run.
  const std::string run_id_;

  std::atomic<std::uint64_t> events_dropped_{0};
  std::atomic<std::uint64_t> slow_closed_{0};
  std::atomic<std::uint64_t> refused_{0};
  std::atomic<std::uint64_t> logins_failed_{0};
  std::atomic<std::uint64_t> tokens_reloaded_{0};

  // The tokens in force and the tokens file's identity when they were read.
  struct FileStamp {
    bool present = false;
    dev_t dev = 0;
    ino_t ino = 0;
    off_t size = 0;
    std::int64_t mtime_ns = 0;
    bool operator==(const FileStamp&) const = default;
  };
  std::mutex tokens_mutex_;
  std::shared_ptr<const Tokens> tokens_;  // guarded by tokens_mutex_
  FileStamp tokens_stamp_;                // guarded by tokens_mutex_

 private:
  Status listenUnix();
  Status listenTcp(const ListenAddress& a, std::optional<asio::ip::tcp::acceptor>& acceptor, std::string& bound);
  void acceptUnix();
  void acceptTcp();
  void acceptHttp();
  void retryAccept(void (Core::*again)());
  void shutdownOnIoThread();
};

// Transports (stream_connection.cpp, http.cpp).
std::shared_ptr<Connection> makeUnixConnection(Core& core, asio::local::stream_protocol::socket socket,
                                               std::shared_ptr<ListenerSlot> slot);
std::shared_ptr<Connection> makeTcpConnection(Core& core, asio::ip::tcp::socket socket,
                                              std::shared_ptr<ListenerSlot> slot, std::string peer);
void startHttpSession(Core& core, asio::ip::tcp::socket socket, std::shared_ptr<ListenerSlot> slot,
                      std::string peer);
// Best effort, never blocking: one line (or one HTTP 503) and close.
void refuseStream(int fd, std::size_t max_connections, bool http);

}  // namespace polarig::protocol::detail
