// JSON-RPC 2.0 over a Unix stream socket, one message per line (PROTOCOL.md).
// The server owns framing, batches, error shapes, the per-connection bounded
// event buffers and the lock check; methods are registered by the daemon.
// Thread-safety: thread-safe (publish() and Reply may be used from any thread;
// handlers run on the server's I/O thread and must not block).
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"

namespace polarig::protocol {

// JSON-RPC error object for an Error (the one table of codes).
nlohmann::json toRpcError(const Error& e);
int rpcCode(ErrorCode c);

// Answers one request exactly once, from any thread. Dropping the last copy
// without answering sends an internal error, so no request goes unanswered.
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
};

using Handler = std::function<void(Call&)>;

// Lock policy hook: given a mutating call's params, an error if it may not run.
using LockCheck = std::function<std::optional<Error>(const nlohmann::json& params)>;

struct ServerOptions {
  std::string socket_path;
  std::size_t max_line_bytes = 1 << 20;   // longer: -32600 message_too_large, close
  std::size_t event_buffer = 1024;        // per connection; oldest dropped beyond
  std::size_t max_connections = 128;
};

class Server {
 public:
  explicit Server(ServerOptions options);
  ~Server();

  // `mutating`: subject to the lock (see PROTOCOL.md "lock").
  void addMethod(const std::string& name, Handler handler, bool mutating);
  void setLockCheck(LockCheck check);
  // Called (on the I/O thread) when a connection closes.
  void onDisconnect(std::function<void(std::uint64_t)> f);

  // Binds the socket (mode 0660). Refuses when a live daemon answers on it;
  // replaces a stale socket file. Creates the parent directory.
  Status listen();
  void start();  // runs the I/O thread
  void stop();   // closes all connections and joins

  // Sends {seq, time, type, ...fields} to every connection subscribed to a
  // matching topic prefix. Never blocks on a slow client. Returns the seq.
  std::uint64_t publish(const std::string& type, nlohmann::json fields);

  std::uint64_t eventsDropped() const;
  std::size_t connections() const;
  const std::string& socketPath() const;

 private:
  struct Impl;
  std::shared_ptr<Impl> impl_;
};

}  // namespace polarig::protocol
