// JSON-RPC 2.0 (PROTOCOL.md) over every transport of version 1.1: the Unix
// socket and TCP (one message per line), and HTTP/1.1 with a WebSocket at
// /rpc (one message per text frame), the console's static files at / and
// read-only take files at /files. One method table, one lock check, one event
// fan-out and one set of per-connection bounds serve them all; roles and
// tokens (auth.login, -32005) are checked here, before any handler runs.
// The server owns framing, batches, error shapes, the per-connection bounded
// event buffers and the lock check; methods are registered by the daemon.
// Thread-safety: thread-safe (publish() and Reply may be used from any thread;
// handlers run on the server's I/O thread and must not block).
// docs/protocol.md "Transport" lists every limit and timeout below.
//
// Behaviour choices the protocol page leaves open (see docs in server.cpp too):
// - Framing: a line may carry up to max_line_bytes bytes before its '\n' (a
//   '\r' before the '\n' counts toward them and is stripped). More than that
//   without a '\n' is answered with -32600 message_too_large and the
//   connection is closed; the server never buffers more than max_line_bytes+1
//   bytes of a line. Empty and whitespace-only lines are ignored.
// - Built-in methods: events.subscribe {topics?} and events.unsubscribe
//   {topics?} (an extension). A topic is a prefix of the event type; "" and
//   "*" both mean every event and are reported as "". Absent topics = [""].
//   Subscribing adds to the connection's topics; unsubscribe without topics
//   removes them all. Both answer {subscribed: [...]} (the topics now held).
// - events.dropped: sent to one connection, just before the next event it
//   receives after its buffer overflowed: params {seq, time, time_ns, type:
//   "events.dropped", count, last_seq}. It takes no new seq: `seq` and
//   `last_seq` are the seq of the last event dropped, so the gap stays visible
//   and seq never goes backwards. It is sent whatever the topics.
// - A client that stops reading: its events are bounded by event_buffer; its
//   responses are never dropped, but once more than max_pending_bytes of them
//   wait to be written the connection is closed (slowClientsClosed()). Reading
//   pauses while more than max_pending_bytes/2 are pending, so a client that
//   pipelines requests is slowed down rather than cut off.
// - Connections beyond max_connections get one -32001 error (reason
//   too_many_connections, id null) and are closed (connectionsRefused()).
#pragma once

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"
#include "polarig/protocol/tokens.h"

namespace polarig::protocol {

// JSON-RPC error object for an Error (the one table of codes):
// {code, message, data: {reason, field?, device?}}. Reentrant.
nlohmann::json toRpcError(const Error& e);
int rpcCode(ErrorCode c);

// Answers one request exactly once, from any thread. Dropping the last copy
// without answering sends an internal error, so no request goes unanswered.
// Only the first answer counts; later ones are ignored (and logged).
// For a notification the answer is discarded. Thread-safety: thread-safe.
class Reply {
 public:
  virtual ~Reply() = default;
  virtual void result(nlohmann::json result) = 0;
  virtual void error(const Error& e) = 0;
};

struct Call {
  std::uint64_t connection = 0;
  const std::string& method;
  const nlohmann::json& params;  // always an object (absent params become {})
  std::shared_ptr<Reply> reply;
  Role role = Role::kOperator;   // the caller's (never kNone: checked before)
};

// Who may call a method. kRead: everyone logged in, viewers included, never
// lock-checked. kChange: operators only, subject to the lock. kControl:
// operators only, not lock-checked (lock.acquire/release answer the lock
// themselves; devices.probe touches hardware).
enum class Access { kRead, kChange, kControl };
const char* toString(Access a);  // "read", "change", "control"

// host:port of a TCP or HTTP listener; port 0 picks a free one.
struct ListenAddress {
  std::string host;  // an IP literal; "0.0.0.0" or "::" for every interface
  int port = 0;
  std::string field;  // the config field it came from, for errors ("server.tcp")
};

using Handler = std::function<void(Call&)>;

// Lock policy hook: given a mutating call's params, an error if it may not run.
// Runs on the I/O thread just before the handler; must not block.
using LockCheck = std::function<std::optional<Error>(const nlohmann::json& params)>;

struct ServerOptions {
  std::string socket_path;
  std::size_t max_line_bytes = 1 << 20;   // longer: -32600 message_too_large, close
  std::size_t event_buffer = 1024;        // per connection; oldest dropped beyond
  std::size_t event_history = 1000;       // recent events kept for events.history (0: none)
  std::size_t max_connections = 128;
  std::size_t max_pending_bytes = 16 << 20;  // unwritten responses; beyond: close
  // Nice value of the I/O thread (-20..19), best effort (lowering it needs
  // CAP_SYS_NICE or RLIMIT_NICE): answers wait less for CPU behind storage
  // encoders and other normal work. 0 leaves it as the process is.
  int io_nice = 0;

  // Network listeners (PROTOCOL.md 1.1 "Transport"); absent: off.
  std::optional<ListenAddress> tcp;   // line-delimited, as the Unix socket
  std::optional<ListenAddress> http;  // HTTP/1.1: /, /rpc (WebSocket), /files
  // Needed for any login; a TCP/HTTP listener without tokens accepts nobody.
  std::shared_ptr<const Tokens> tokens;
  // Where `tokens` came from: re-read when its mtime, size or inode changes,
  // checked at each token check (login, bearer upgrade, /files); a file that
  // cannot be read or is refused keeps the tokens loaded before. Empty: never.
  std::filesystem::path tokens_file;
  std::filesystem::path console_dir;  // served at /; missing: a page says so
  std::filesystem::path files_root;   // served read-only at /files; empty: 404
  // A TCP/WebSocket connection that has not logged in after this is closed.
  std::chrono::milliseconds login_timeout{10'000};
  // A failed login is answered after base * 2^(n-1), at most max, n the
  // failures on that connection or from that peer address in the last
  // login_failure_window, whichever is larger; reading pauses meanwhile.
  std::chrono::milliseconds login_delay_base{250};
  std::chrono::milliseconds login_delay_max{4'000};
  std::chrono::seconds login_failure_window{60};
  int max_login_failures = 10;  // per connection; then it is closed
  std::size_t max_header_bytes = 8 * 1024;  // HTTP request line + headers; beyond: 431
  std::chrono::seconds http_idle_timeout{30};  // between HTTP requests; then closed
  std::size_t file_workers = 2;     // threads for /files and / (stat, read, previews)
  std::size_t max_file_jobs = 32;   // waiting or running; beyond: 503
  int max_preview_size = 2048;      // ?size=N for previews: 16..this
};

class Server {
 public:
  explicit Server(ServerOptions options);
  ~Server();  // stop()s
  Server(const Server&) = delete;
  Server& operator=(const Server&) = delete;

  // `mutating`: subject to the lock (see PROTOCOL.md "lock") and refused to
  // viewers: Access::kChange, else kRead. May be called at any time;
  // re-registering a name replaces it. events.*, auth.login and
  // rig.connections are built in.
  void addMethod(const std::string& name, Handler handler, bool mutating);
  void addMethod(const std::string& name, Handler handler, Access access);
  // Every registered method a viewer may not call (kChange and kControl),
  // sorted; for tests and docs.
  std::vector<std::string> operatorOnlyMethods() const;
  // Every method, built-ins included, with who may call it (rig.info's
  // "methods": a console greys out what its role may not do).
  std::map<std::string, Access> methodTable() const;
  // Set these two before start().
  void setLockCheck(LockCheck check);
  // Called (on the I/O thread) when a connection closes, stop() included.
  void onDisconnect(std::function<void(std::uint64_t)> f);

  // Binds the socket (mode 0660). Refuses when a live daemon answers on it
  // (NotAllowed, reason "socket_in_use"); replaces a stale socket file;
  // refuses to remove anything that is not a socket. Creates the parent
  // directory (0755). Then binds the TCP and HTTP listeners, if any (an
  // error names the field and address: "server.http 127.0.0.1:7611: ...").
  Status listen();
  void start();  // runs the I/O thread
  // Closes all connections, joins, unlinks the socket file. Idempotent. Not
  // from a handler (it joins the I/O thread).
  void stop();

  // Sends {seq, time, time_ns, type, ...fields} to every connection subscribed
  // to a matching topic prefix. Never blocks on a slow client. Returns the seq
  // (global, from 1, +1 per call, whether or not anyone is subscribed).
  std::uint64_t publish(const std::string& type, nlohmann::json fields);

  std::uint64_t eventsDropped() const;      // over all connections, ever
  std::uint64_t slowClientsClosed() const;  // closed for max_pending_bytes
  std::uint64_t connectionsRefused() const; // beyond max_connections
  std::size_t connections() const;           // JSON-RPC connections, every transport
  std::uint64_t loginsFailed() const;
  std::uint64_t tokensReloaded() const;  // times the tokens file was re-read and taken
  const std::string& socketPath() const;
  // The bound "host:port" after listen() (port 0 resolved); empty when off.
  std::string tcpAddress() const;
  std::string httpAddress() const;

 private:
  struct Impl;
  std::shared_ptr<Impl> impl_;
};

}  // namespace polarig::protocol
