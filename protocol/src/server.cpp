// The JSON-RPC server core: one asio I/O thread owns the acceptors and every
// connection; publish() and Reply reach it by posting. The transports are in
// stream_connection.cpp (Unix socket, TCP) and http.cpp (HTTP, WebSocket).
// See server.h for the behaviour choices (framing limit, events.dropped, caps).
#include "polarig/protocol/server.h"

#include <fcntl.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <filesystem>
#include <random>
#include <utility>

#include <spdlog/spdlog.h>

#include "core.h"
#include "files.h"
#include "jsonrpc.h"
#include "polarig/common/clock.h"

namespace polarig::protocol {
namespace detail {
namespace {

using asio::local::stream_protocol;

// accept() failing (EMFILE, ENFILE) must not spin the I/O thread.
constexpr auto kAcceptRetry = std::chrono::milliseconds(100);
// Peer addresses remembered for the login slow-down; the oldest go first.
constexpr std::size_t kMaxTrackedPeers = 4096;

void setCloexec(int fd) { ::fcntl(fd, F_SETFD, FD_CLOEXEC); }

// True when something accepts connections on `path`: another daemon owns it.
bool peerAlive(const std::string& path) {
  const int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return false;
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  std::memcpy(addr.sun_path, path.c_str(), path.size() + 1);
  const int rc = ::connect(fd, reinterpret_cast<const sockaddr*>(&addr), sizeof addr);
  const int err = errno;
  ::close(fd);
  // EAGAIN: its backlog is full, so it is very much alive.
  return rc == 0 || err == EAGAIN;
}

Error unauthorized(const std::string& reason, const std::string& message) {
  return makeError(ErrorCode::Unauthorized, reason, message);
}

// Answers a request once from any thread by posting to the I/O thread.
// Without a sink (a notification) answers go nowhere.
class ReplyImpl final : public Reply {
 public:
  ReplyImpl(std::weak_ptr<Core> core, std::shared_ptr<ResponseSink> sink, std::size_t slot, json id,
            std::string method)
      : core_(std::move(core)), sink_(std::move(sink)), slot_(slot), id_(std::move(id)), method_(std::move(method)) {}

  ~ReplyImpl() override {
    if (answered_.exchange(true) || !sink_) return;
    spdlog::error("protocol: {} (id {}) was dropped without an answer", method_, id_.dump());
    send(errorResponse(id_, rpcError(kInternalError, "unanswered",
                                     "The daemon dropped this request without answering (a bug); "
                                     "see its log.",
                                     {{"method", method_}})));
  }

  void result(json result) override {
    if (claim()) send(resultResponse(id_, std::move(result)));
  }
  void error(const Error& e) override {
    if (claim()) send(errorResponse(id_, toRpcError(e)));
  }

 private:
  bool claim() {
    if (!answered_.exchange(true)) return true;
    spdlog::warn("protocol: {} (id {}) answered twice; the second answer is ignored", method_, id_.dump());
    return false;
  }

  void send(json response) {
    if (!sink_) return;
    auto core = core_.lock();
    if (!core) return;  // the server is gone; nobody to answer
    if (core->io_.get_executor().running_in_this_thread()) {
      // Answered inside the handler: deliver now, so the connection's
      // pending-bytes backpressure sees it before the next message is read.
      auto sink = std::move(sink_);
      sink->deliver(slot_, std::move(response));
      return;
    }
    asio::post(core->io_, [sink = std::move(sink_), slot = slot_, response = std::move(response)]() mutable {
      sink->deliver(slot, std::move(response));
    });
  }

  std::weak_ptr<Core> core_;
  std::shared_ptr<ResponseSink> sink_;
  std::size_t slot_;
  json id_;
  std::string method_;
  std::atomic<bool> answered_{false};
};

class SingleSink final : public ResponseSink {
 public:
  explicit SingleSink(std::weak_ptr<Connection> conn) : conn_(std::move(conn)) {}
  void deliver(std::size_t, std::optional<json> response) override {
    if (!response) return;
    if (auto conn = conn_.lock()) conn->sendResponse(toLine(*response));
  }

 private:
  std::weak_ptr<Connection> conn_;
};

// Collects a batch's answers in element order and sends them as one array
// once every element has answered; nothing if all were notifications.
class BatchSink final : public ResponseSink {
 public:
  BatchSink(std::weak_ptr<Connection> conn, std::size_t n) : conn_(std::move(conn)), slots_(n), remaining_(n) {}
  void deliver(std::size_t slot, std::optional<json> response) override {
    slots_.at(slot) = std::move(response);
    if (--remaining_ > 0) return;
    json out = json::array();
    for (auto& s : slots_)
      if (s) out.push_back(std::move(*s));
    if (out.empty()) return;
    if (auto conn = conn_.lock()) conn->sendResponse(toLine(out));
  }

 private:
  std::weak_ptr<Connection> conn_;
  std::vector<std::optional<json>> slots_;
  std::size_t remaining_;
};

bool isBlank(std::string_view s) {
  return std::all_of(s.begin(), s.end(), [](char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\n'; });
}

// Appends params.topics (if present) to `out`, "*" read as "" (everything);
// false when it is not an array of strings.
bool parseTopics(const json& params, std::vector<std::string>& out) {
  auto it = params.find("topics");
  if (it == params.end()) return true;
  if (!it->is_array() || !std::all_of(it->begin(), it->end(), [](const json& t) { return t.is_string(); }))
    return false;
  for (const auto& t : *it) out.push_back(t == "*" ? std::string() : t.get<std::string>());
  return true;
}

json topicsError() {
  return {{"error", rpcError(kInvalidParams, "wrong_type", "\"topics\" must be an array of strings.",
                             {{"field", "topics"}})}};
}

}  // namespace

std::int64_t monotonicNs() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

// ---- Connection ------------------------------------------------------------

Connection::Connection(Core& core, std::uint64_t id, std::shared_ptr<ListenerSlot> slot, Role role,
                       std::string peer)
    : core_(core), id_(id), slot_(std::move(slot)), role_(role), peer_(std::move(peer)),
      close_timer_(core.io_), login_timer_(core.io_) {}

std::size_t Connection::maxMessageBytes() const { return core_.options_.max_line_bytes; }
std::size_t Connection::maxPendingBytes() const { return core_.options_.max_pending_bytes; }

void Connection::start() {
  single_sink_ = std::make_shared<SingleSink>(weak_from_this());
  if (role_ == Role::kNone) {
    login_timer_.expires_after(core_.options_.login_timeout);
    login_timer_.async_wait([self = shared_from_this()](const error_code& ec) {
      if (ec || self->closed_ || self->role_ != Role::kNone) return;
      spdlog::info("protocol: {} connection {} from {} did not log in within {} ms; closing it",
                   self->transportName(), self->id_, self->peer_, self->core_.options_.login_timeout.count());
      self->sendResponse(toLine(errorResponse(
          nullptr, toRpcError(unauthorized("login_required", "No auth.login within " +
                                                                 std::to_string(self->core_.options_.login_timeout.count()) +
                                                                 " ms; the connection is closed.")))));
      self->closeAfterFlush();
    });
  }
  startTransport();
}

json Connection::describe() const {
  json j = {{"id", id_},
            {"transport", transportName()},
            {"role", toString(role_)},
            {"age_s", std::chrono::duration<double>(std::chrono::steady_clock::now() - opened_).count()}};
  if (!peer_.empty()) j["peer"] = peer_;
  return j;
}

void Connection::refuseTooLarge() {
  spdlog::warn("protocol: {} connection {} sent a message over {} bytes; closing it", transportName(), id_,
               maxMessageBytes());
  sendResponse(toLine(errorResponse(nullptr, rpcError(kInvalidRequest, "message_too_large",
                                                      "Message longer than " + std::to_string(maxMessageBytes()) +
                                                          " bytes; the connection is closed."))));
  closeAfterFlush();
}

void Connection::handleMessage(std::string_view line) {
  if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
  if (isBlank(line)) return;
  json msg = json::parse(line.begin(), line.end(), nullptr, /*allow_exceptions=*/false);
  if (msg.is_discarded()) {
    single_sink_->deliver(0, errorResponse(nullptr, rpcError(kParseError, "invalid_json", "The line is not valid JSON.")));
    return;
  }
  if (msg.is_array()) {
    if (msg.empty()) {
      single_sink_->deliver(0, errorResponse(nullptr, rpcError(kInvalidRequest, "not_jsonrpc", "Empty batch.")));
      return;
    }
    auto batch = std::make_shared<BatchSink>(weak_from_this(), msg.size());
    for (std::size_t i = 0; i < msg.size(); ++i) dispatch(msg[i], batch, i, true);
    return;
  }
  dispatch(msg, single_sink_, 0, false);
}

void Connection::dispatch(const json& msg, const std::shared_ptr<ResponseSink>& sink, std::size_t slot,
                          bool in_batch) {
  // Invalid requests are always answered (id null unless it was usable);
  // errors about a valid notification are not (JSON-RPC 2.0 section 4.1).
  auto invalid = [&](const json& id, const std::string& message) {
    sink->deliver(slot, errorResponse(id, rpcError(kInvalidRequest, "not_jsonrpc", message)));
  };
  if (!msg.is_object()) return invalid(nullptr, "A request must be a JSON object.");

  json id = nullptr;
  bool has_id = false;
  if (auto it = msg.find("id"); it != msg.end()) {
    if (!it->is_string() && !it->is_number() && !it->is_null())
      return invalid(nullptr, "\"id\" must be a string, a number or null.");
    id = *it;
    has_id = true;
  }
  if (auto it = msg.find("jsonrpc"); it == msg.end() || !it->is_string() || *it != "2.0")
    return invalid(id, "\"jsonrpc\" must be \"2.0\".");
  auto mit = msg.find("method");
  if (mit == msg.end() || !mit->is_string()) return invalid(id, "\"method\" must be a string.");
  const std::string& method = mit->get_ref<const std::string&>();

  auto answerError = [&](json error) {
    sink->deliver(slot, has_id ? std::optional<json>(errorResponse(id, std::move(error))) : std::nullopt);
  };
  auto answerResult = [&](json result) {
    sink->deliver(slot, has_id ? std::optional<json>(resultResponse(id, std::move(result))) : std::nullopt);
  };

  static const json kNoParams = json::object();
  const json* params = &kNoParams;
  if (auto pit = msg.find("params"); pit != msg.end()) {
    if (pit->is_array())
      return answerError(rpcError(kInvalidParams, "wrong_type", "Params must be named (a JSON object), not an array.",
                                  {{"field", "params"}}));
    if (!pit->is_object()) return invalid(id, "\"params\" must be an object.");
    params = &*pit;
  }

  if (method == kLogin) return login(id, has_id, *params, sink, slot, in_batch);
  // Before a login nothing else is even looked up: an unknown method and a
  // known one get the same answer.
  if (role_ == Role::kNone)
    return answerError(toRpcError(unauthorized(
        "login_required", "Log in first: call auth.login {token} (a token from the daemon's tokens file).")));

  if (method == kSubscribe || method == kUnsubscribe) {
    json result = method == kSubscribe ? subscribe(*params) : unsubscribe(*params);
    if (result.contains("error")) return answerError(std::move(result["error"]));
    return answerResult(std::move(result));
  }
  if (method == kConnections) return answerResult({{"connections", core_.connectionList()}, {"you", id_}});
  if (method == kHistory) {
    json result = core_.history(*params);
    if (result.contains("error")) return answerError(std::move(result["error"]));
    return answerResult(std::move(result));
  }

  auto m = core_.findMethod(method);
  if (!m)
    return answerError(rpcError(kMethodNotFound, "unknown_method", "Unknown method \"" + method + "\".",
                                {{"method", method}}));

  if (m->access != Access::kRead && role_ != Role::kOperator)
    return answerError(toRpcError(unauthorized(
        "read_only", "This connection is logged in as a viewer, which may not call " + method +
                         "; log in with an operator token to change anything.")));

  if (m->access == Access::kChange && core_.lock_check_) {
    std::optional<Error> refused;
    try {
      refused = core_.lock_check_(*params);
    } catch (const std::exception& e) {
      spdlog::error("protocol: lock check for {} threw: {}", method, e.what());
      refused = makeError(ErrorCode::Internal, "internal", "Lock check failed; see the daemon log.");
    }
    if (refused) return answerError(toRpcError(*refused));
  }

  auto reply = std::make_shared<ReplyImpl>(core_.weak_from_this(), has_id ? sink : nullptr, slot, id, method);
  // A notification's batch slot is settled now; its handler still runs.
  if (!has_id) sink->deliver(slot, std::nullopt);
  std::weak_ptr<Reply> weak_reply = reply;
  Call call{id_, method, *params, std::move(reply), role_};
  try {
    (*m->handler)(call);
  } catch (const std::exception& e) {
    spdlog::error("protocol: handler for {} threw: {}", method, e.what());
    if (auto r = weak_reply.lock())
      r->error(makeError(ErrorCode::Internal, "internal", "Internal error; see the daemon log."));
  } catch (...) {
    spdlog::error("protocol: handler for {} threw a non-exception", method);
    if (auto r = weak_reply.lock())
      r->error(makeError(ErrorCode::Internal, "internal", "Internal error; see the daemon log."));
  }
}

// auth.login {token} -> {role}. A wrong token is answered late (the slow-down
// of docs/protocol.md) and input waits meanwhile, so guesses cannot be
// pipelined; in a batch it is refused outright for the same reason.
void Connection::login(const json& id, bool has_id, const json& params, const std::shared_ptr<ResponseSink>& sink,
                       std::size_t slot, bool in_batch) {
  auto answer = [sink, slot, id, has_id](std::optional<json> error, json result) {
    if (!has_id) return sink->deliver(slot, std::nullopt);
    sink->deliver(slot, error ? errorResponse(id, std::move(*error)) : resultResponse(id, std::move(result)));
  };
  if (in_batch)
    return answer(rpcError(kInvalidRequest, "not_jsonrpc", "auth.login must be sent on its own, not in a batch."), {});
  auto it = params.find("token");
  if (it == params.end())
    return answer(toRpcError(paramError("token", "missing", "auth.login needs {token}.")), {});
  if (!it->is_string())
    return answer(toRpcError(paramError("token", "wrong_type", "\"token\" must be a string.")), {});
  const auto role = core_.checkToken(it->get_ref<const std::string&>());
  if (role) {
    role_ = *role;
    login_failures_ = 0;
    login_timer_.cancel();
    spdlog::info("protocol: {} connection {}{}{} logged in as {}", transportName(), id_, peer_.empty() ? "" : " from ",
                 peer_, toString(role_));
    return answer(std::nullopt, {{"role", toString(role_)}, {"connection", id_}});
  }
  ++core_.logins_failed_;
  ++login_failures_;
  const int peer_failures = peer_.empty() ? 0 : core_.noteLoginFailure(peer_);
  const auto delay = core_.loginDelay(std::max(login_failures_, peer_failures));
  // The token is never logged, not even in part.
  spdlog::warn("protocol: {} connection {}{}{}: wrong token (failure {} here, {} from that address); answering in {} ms",
               transportName(), id_, peer_.empty() ? "" : " from ", peer_, login_failures_, peer_failures,
               delay.count());
  login_wait_ = true;
  auto timer = std::make_shared<asio::steady_timer>(core_.io_, delay);
  timer->async_wait([self = shared_from_this(), timer, answer](const error_code&) {
    self->login_wait_ = false;
    if (self->closed_) return;
    answer(toRpcError(unauthorized("bad_token", "That token is not valid here; check the tokens file of the daemon.")),
           {});
    if (self->login_failures_ >= self->core_.options_.max_login_failures) {
      spdlog::warn("protocol: {} connection {}: {} failed logins; closing it", self->transportName(), self->id_,
                   self->login_failures_);
      self->closeAfterFlush();
      return;
    }
    self->pumpInput();
  });
}

// {topics?: [prefix, ...]}: adds prefixes ("" or "*" = everything).
json Connection::subscribe(const json& params) {
  std::vector<std::string> add;
  if (!parseTopics(params, add)) return topicsError();
  if (!params.contains("topics")) add.emplace_back();  // everything
  std::lock_guard lock(core_.events_mutex_);
  if (!subscription_) {
    subscription_ = std::make_shared<Subscription>();
    subscription_->owner = weak_from_this();
    core_.subscriptions_.push_back(subscription_);
  }
  auto& topics = subscription_->topics;
  for (auto& t : add)
    if (std::find(topics.begin(), topics.end(), t) == topics.end()) topics.push_back(std::move(t));
  return {{"subscribed", topics}};
}

// {topics?: [prefix, ...]}: removes those prefixes, or all of them.
json Connection::unsubscribe(const json& params) {
  std::optional<std::vector<std::string>> remove;
  if (params.contains("topics")) {
    remove.emplace();
    if (!parseTopics(params, *remove)) return topicsError();
  }
  std::lock_guard lock(core_.events_mutex_);
  if (!subscription_) return {{"subscribed", json::array()}};
  auto& topics = subscription_->topics;
  if (!remove) {
    topics.clear();
  } else {
    std::erase_if(topics, [&](const std::string& t) {
      return std::find(remove->begin(), remove->end(), t) != remove->end();
    });
  }
  return {{"subscribed", topics}};
}

void Connection::sendResponse(std::string line) {
  if (closed_) return;
  // One response of any size may go out to a client that keeps up; a client
  // with responses already waiting is cut off once they pass the cap.
  if (pending_bytes_ > 0 && pending_bytes_ + line.size() > maxPendingBytes()) {
    ++core_.slow_closed_;
    spdlog::warn("protocol: {} connection {} does not read its responses ({} bytes waiting); closing it",
                 transportName(), id_, pending_bytes_);
    close("too many unread responses");
    return;
  }
  pending_bytes_ += line.size();
  responses_.push_back(std::move(line));
  flush();
}

void Connection::flush() {
  if (writing_ || closed_) return;
  out_.clear();
  inflight_response_bytes_ = 0;
  while (!responses_.empty()) {
    inflight_responses_.push_back(std::move(responses_.front()));
    responses_.pop_front();
  }
  std::deque<QueuedEvent> events;
  std::uint64_t dropped = 0;
  std::uint64_t last_dropped = 0;
  if (subscription_ && !closing_) {
    std::lock_guard lock(core_.events_mutex_);
    events.swap(subscription_->queue);
    dropped = std::exchange(subscription_->dropped, 0);
    last_dropped = subscription_->last_dropped_seq;
    subscription_->wake_pending = false;
  }
  for (const auto& r : inflight_responses_) {
    out_.emplace_back(r);
    inflight_response_bytes_ += r.size();
  }
  if (dropped > 0) {
    // No new seq (it would be a gap on every other connection): it carries
    // the last dropped seq, so seq never goes backwards on this connection.
    inflight_notice_ = toLine({{"jsonrpc", "2.0"},
                               {"method", "event"},
                               {"params",
                                {{"seq", last_dropped},
                                 {"time", isoUtc(std::chrono::system_clock::now())},
                                 {"time_ns", monotonicNs()},
                                 {"type", "events.dropped"},
                                 {"count", dropped},
                                 {"last_seq", last_dropped}}}});
    out_.emplace_back(inflight_notice_);
  }
  for (auto& e : events) {
    inflight_events_.push_back(std::move(e.line));
    out_.emplace_back(*inflight_events_.back());
  }
  if (out_.empty()) {
    if (closing_) close("closed after its last response");
    return;
  }
  writing_ = true;
  writeMessages(out_);
}

void Connection::onWritten(const error_code& ec) {
  writing_ = false;
  pending_bytes_ -= inflight_response_bytes_;
  inflight_response_bytes_ = 0;
  inflight_responses_.clear();
  inflight_events_.clear();
  inflight_notice_.clear();
  out_.clear();
  if (closed_) return;
  if (ec) {
    // EPIPE / ECONNRESET: the client went away mid-write. Only it is affected.
    close(ec.message());
    return;
  }
  if (!inputBlocked()) {
    pumpInput();
    if (closed_) return;
  }
  flush();
}

void Connection::closeAfterFlush() {
  if (closing_ || closed_) return;
  closing_ = true;
  dropSubscription();
  close_timer_.expires_after(kCloseGrace);
  close_timer_.async_wait([self = shared_from_this()](const error_code& ec) {
    if (!ec) self->close("did not read its last response");
  });
  flush();
}

void Connection::dropSubscription() {
  if (!subscription_) return;
  std::lock_guard lock(core_.events_mutex_);
  std::erase(core_.subscriptions_, subscription_);
  subscription_->queue.clear();
  subscription_.reset();
}

void Connection::close(std::string_view why) {
  if (closed_) return;
  auto self = shared_from_this();  // connectionClosed() drops the server's reference
  closed_ = true;
  spdlog::debug("protocol: {} connection {} closed: {}", transportName(), id_, why);
  dropSubscription();
  close_timer_.cancel();
  login_timer_.cancel();
  closeTransport();
  responses_.clear();
  core_.connectionClosed(id_);
  slot_.reset();
}

// ---- Core ------------------------------------------------------------------

namespace {
std::string randomRunId() {
  std::random_device rd;
  std::uniform_int_distribution<int> hex(0, 15);
  std::string id(16, '0');
  for (auto& c : id) c = "0123456789abcdef"[hex(rd)];
  return id;
}
}  // namespace

namespace {
Core::FileStamp stampOf(const std::filesystem::path& file) {
  struct stat st {};
  Core::FileStamp s;
  if (file.empty() || ::stat(file.c_str(), &st) != 0) return s;
  s.present = true;
  s.dev = st.st_dev;
  s.ino = st.st_ino;
  s.size = st.st_size;
  s.mtime_ns = static_cast<std::int64_t>(st.st_mtim.tv_sec) * 1'000'000'000 + st.st_mtim.tv_nsec;
  return s;
}
}  // namespace

std::optional<Role> Core::checkToken(std::string_view token) {
  std::shared_ptr<const Tokens> tokens;
  {
    std::lock_guard lock(tokens_mutex_);
    if (!options_.tokens_file.empty()) {
      const FileStamp now = stampOf(options_.tokens_file);
      if (!(now == tokens_stamp_)) {
        // Once per change: a refused file is not re-read until it changes again.
        tokens_stamp_ = now;
        const std::string file = options_.tokens_file.string();
        if (!now.present) {
          spdlog::warn("protocol: tokens file {} is gone; the tokens read before stay in force", file);
        } else if (auto loaded = Tokens::load(options_.tokens_file); !loaded) {
          spdlog::warn("protocol: tokens file {} changed but is not used: {}; the tokens read before stay in force",
                       file, loaded.error().message);
        } else {
          tokens_ = std::make_shared<const Tokens>(std::move(loaded).value());
          ++tokens_reloaded_;
          spdlog::info("protocol: tokens file {} changed: re-read, {} tokens (connections keep their roles)", file,
                       tokens_->size());
        }
      }
    }
    tokens = tokens_;
  }
  return tokens ? tokens->check(token) : std::nullopt;
}

Core::Core(ServerOptions options)
    : options_(std::move(options)), accept_retry_(io_), run_id_(randomRunId()) {
  tokens_ = options_.tokens;
  tokens_stamp_ = stampOf(options_.tokens_file);
  options_.event_buffer = std::max<std::size_t>(options_.event_buffer, 1);
  options_.file_workers = std::max<std::size_t>(options_.file_workers, 1);
}

Status Core::listenUnix() {
  const std::string& path = options_.socket_path;
  if (path.empty()) return paramError("socket_path", "missing", "No socket path given.");
  if (path.size() >= sizeof(sockaddr_un::sun_path))
    return paramError("socket_path", "too_long",
                      "Socket path " + path + " is longer than " + std::to_string(sizeof(sockaddr_un::sun_path) - 1) +
                          " bytes.");

  namespace fs = std::filesystem;
  const fs::path parent = fs::path(path).parent_path();
  if (!parent.empty()) {
    std::error_code ec;
    if (fs::create_directories(parent, ec)) fs::permissions(parent, fs::perms(0755), ec);
    if (ec)
      return makeError(ErrorCode::Storage, "io_error",
                       "Cannot create the socket directory " + parent.string() + ": " + ec.message() + ".");
  }

  struct stat st {};
  if (::lstat(path.c_str(), &st) == 0) {
    if (!S_ISSOCK(st.st_mode))
      return makeError(ErrorCode::NotAllowed, "socket_path_not_socket",
                       path + " exists and is not a socket; remove it or choose another --socket.");
    if (peerAlive(path))
      return makeError(ErrorCode::NotAllowed, "socket_in_use",
                       "another polarigd is running on " + path + "; stop it or choose another --socket.");
    if (::unlink(path.c_str()) != 0 && errno != ENOENT)
      return makeError(ErrorCode::Storage, "io_error",
                       "Cannot remove the stale socket " + path + ": " + std::strerror(errno) + ".");
    spdlog::info("protocol: replaced stale socket {}", path);
  }

  error_code ec;
  stream_protocol::acceptor acceptor(io_);
  acceptor.open(stream_protocol(), ec);
  if (!ec) setCloexec(acceptor.native_handle());
  if (!ec) acceptor.bind(stream_protocol::endpoint(path), ec);
  if (ec == asio::error::address_in_use)
    return makeError(ErrorCode::NotAllowed, "socket_in_use",
                     "another polarigd is running on " + path + "; stop it or choose another --socket.");
  if (ec) return makeError(ErrorCode::Storage, "io_error", "Cannot bind the socket " + path + ": " + ec.message() + ".");
  // Before listen(), so nobody connects while the mode is still the umask's.
  if (::chmod(path.c_str(), 0660) != 0) {
    const int err = errno;
    ::unlink(path.c_str());
    return makeError(ErrorCode::Storage, "io_error", "Cannot set mode 0660 on " + path + ": " + std::strerror(err) + ".");
  }
  if (::lstat(path.c_str(), &st) == 0) {
    socket_ino_ = st.st_ino;
    socket_dev_ = st.st_dev;
  }
  bound_ = true;
  acceptor.listen(asio::socket_base::max_listen_connections, ec);
  if (ec) {
    ::unlink(path.c_str());
    bound_ = false;
    return makeError(ErrorCode::Storage, "io_error", "Cannot listen on " + path + ": " + ec.message() + ".");
  }
  unix_acceptor_.emplace(std::move(acceptor));
  unix_listener_.address = path;
  spdlog::info("protocol: listening on {}", path);
  return {};
}

Status Core::listenTcp(const ListenAddress& a, std::optional<asio::ip::tcp::acceptor>& out, std::string& bound) {
  const std::string where = (a.field.empty() ? std::string("listener") : a.field) + " " + a.host + ":" +
                            std::to_string(a.port);
  error_code ec;
  const auto address = asio::ip::make_address(a.host, ec);
  if (ec || a.port < 0 || a.port > 65535)
    return makeError(ErrorCode::InvalidParams, "bad_address", where + ": not an IP address and port.");
  asio::ip::tcp::endpoint endpoint(address, static_cast<unsigned short>(a.port));
  asio::ip::tcp::acceptor acceptor(io_);
  acceptor.open(endpoint.protocol(), ec);
  if (!ec) setCloexec(acceptor.native_handle());
  if (!ec) acceptor.set_option(asio::socket_base::reuse_address(true), ec);
  if (!ec) acceptor.bind(endpoint, ec);
  if (!ec) acceptor.listen(asio::socket_base::max_listen_connections, ec);
  if (ec) return makeError(ErrorCode::NotAllowed, "cannot_listen", where + ": cannot listen: " + ec.message() + ".");
  const auto local = acceptor.local_endpoint(ec);
  bound = (local.address().is_v6() ? "[" + local.address().to_string() + "]" : local.address().to_string()) + ":" +
          std::to_string(local.port());
  if (!local.address().is_loopback())
    spdlog::warn("protocol: {} listens on {}, reachable from other machines (as configured)", a.field, bound);
  out.emplace(std::move(acceptor));
  return {};
}

Status Core::listen() {
  if (unix_acceptor_) return makeError(ErrorCode::NotAllowed, "already_listening", "Already listening.");
  if (auto st = listenUnix(); !st) return st;
  auto undo = [this] {
    error_code ignored;
    if (unix_acceptor_) unix_acceptor_->close(ignored);
    unix_acceptor_.reset();
    if (tcp_acceptor_) tcp_acceptor_->close(ignored);
    tcp_acceptor_.reset();
    if (bound_) ::unlink(options_.socket_path.c_str());
    bound_ = false;
  };
  if (options_.tcp) {
    if (auto st = listenTcp(*options_.tcp, tcp_acceptor_, tcp_address_); !st) {
      undo();
      return st;
    }
    tcp_listener_.address = tcp_address_;
    spdlog::info("protocol: listening on tcp://{} (JSON-RPC lines, auth.login first)", tcp_address_);
  }
  if (options_.http) {
    if (auto st = listenTcp(*options_.http, http_acceptor_, http_address_); !st) {
      undo();
      return st;
    }
    http_listener_.address = http_address_;
    file_pool_.emplace(options_.file_workers);
    spdlog::info("protocol: listening on http://{} (console at /, WebSocket at /rpc, files at /files)", http_address_);
  }
  return {};
}

void Core::start() {
  std::lock_guard lock(lifecycle_mutex_);
  if (!unix_acceptor_ || thread_.joinable() || stopped_) return;
  work_.emplace(io_.get_executor());
  acceptUnix();
  if (tcp_acceptor_) acceptTcp();
  if (http_acceptor_) acceptHttp();
  thread_ = std::thread([this] {
    if (options_.io_nice != 0) {
      if (const int err = setThisThreadNice(options_.io_nice); err != 0)
        spdlog::info("protocol: I/O thread stays at the process's nice value ({}); server.io_nice {} "
                     "needs CAP_SYS_NICE or RLIMIT_NICE",
                     std::strerror(err), options_.io_nice);
    }
    for (;;) {
      try {
        io_.run();
        return;
      } catch (const std::exception& e) {
        // A bug in one handler must not take the whole control socket down.
        spdlog::error("protocol: I/O handler threw: {}", e.what());
      }
    }
  });
}

void Core::retryAccept(void (Core::*again)()) {
  accept_retry_.expires_after(kAcceptRetry);
  accept_retry_.async_wait([this, again](const error_code& wait_ec) {
    if (!wait_ec) (this->*again)();
  });
}

void Core::adopt(const std::shared_ptr<Connection>& conn) {
  connections_.emplace(conn->id(), conn);
  connection_count_ = connections_.size();
  spdlog::debug("protocol: connection {} opened", conn->id());
  conn->start();
}

void Core::acceptUnix() {
  unix_acceptor_->async_accept([this](const error_code& ec, stream_protocol::socket socket) {
    if (ec == asio::error::operation_aborted || !unix_acceptor_->is_open()) return;
    if (ec) {
      spdlog::warn("protocol: accept failed: {}; retrying", ec.message());
      return retryAccept(&Core::acceptUnix);
    }
    setCloexec(socket.native_handle());
    if (unix_listener_.open >= options_.max_connections) {
      ++refused_;
      ++unix_listener_.refused;
      spdlog::warn("protocol: refusing a connection on the Unix socket: {} already open", options_.max_connections);
      refuseStream(socket.native_handle(), options_.max_connections, false);
    } else {
      adopt(makeUnixConnection(*this, std::move(socket), std::make_shared<ListenerSlot>(unix_listener_)));
    }
    acceptUnix();
  });
}

namespace {
std::string peerName(const asio::ip::tcp::socket& s) {
  error_code ec;
  const auto ep = s.remote_endpoint(ec);
  if (ec) return "?";
  return ep.address().to_string();  // the port is left out: failures count per address
}
}  // namespace

void Core::acceptTcp() {
  tcp_acceptor_->async_accept([this](const error_code& ec, asio::ip::tcp::socket socket) {
    if (ec == asio::error::operation_aborted || !tcp_acceptor_->is_open()) return;
    if (ec) {
      spdlog::warn("protocol: tcp accept failed: {}; retrying", ec.message());
      return retryAccept(&Core::acceptTcp);
    }
    setCloexec(socket.native_handle());
    error_code ignored;
    socket.set_option(asio::ip::tcp::no_delay(true), ignored);  // events are small and wanted now
    if (tcp_listener_.open >= options_.max_connections) {
      ++refused_;
      ++tcp_listener_.refused;
      spdlog::warn("protocol: refusing a TCP connection from {}: {} already open", peerName(socket),
                   options_.max_connections);
      refuseStream(socket.native_handle(), options_.max_connections, false);
    } else {
      auto peer = peerName(socket);
      adopt(makeTcpConnection(*this, std::move(socket), std::make_shared<ListenerSlot>(tcp_listener_), peer));
    }
    acceptTcp();
  });
}

void Core::acceptHttp() {
  http_acceptor_->async_accept([this](const error_code& ec, asio::ip::tcp::socket socket) {
    if (ec == asio::error::operation_aborted || !http_acceptor_->is_open()) return;
    if (ec) {
      spdlog::warn("protocol: http accept failed: {}; retrying", ec.message());
      return retryAccept(&Core::acceptHttp);
    }
    setCloexec(socket.native_handle());
    error_code ignored;
    socket.set_option(asio::ip::tcp::no_delay(true), ignored);
    if (http_listener_.open >= options_.max_connections) {
      ++refused_;
      ++http_listener_.refused;
      spdlog::warn("protocol: refusing an HTTP connection from {}: {} already open", peerName(socket),
                   options_.max_connections);
      refuseStream(socket.native_handle(), options_.max_connections, true);
    } else {
      auto peer = peerName(socket);
      startHttpSession(*this, std::move(socket), std::make_shared<ListenerSlot>(http_listener_), peer);
    }
    acceptHttp();
  });
}

int Core::noteLoginFailure(const std::string& peer) {
  const auto now = std::chrono::steady_clock::now();
  if (login_failures_.size() >= kMaxTrackedPeers && !login_failures_.count(peer)) {
    // Forget the stalest address; a flood of new addresses cannot grow this.
    auto oldest = std::min_element(login_failures_.begin(), login_failures_.end(),
                                   [](const auto& a, const auto& b) { return a.second.last < b.second.last; });
    login_failures_.erase(oldest);
  }
  auto& f = login_failures_[peer];
  if (now - f.last > options_.login_failure_window) f.count = 0;
  ++f.count;
  f.last = now;
  return f.count;
}

std::chrono::milliseconds Core::loginDelay(int failures) const {
  auto d = options_.login_delay_base;
  for (int i = 1; i < failures && d < options_.login_delay_max; ++i) d *= 2;
  return std::min(d, options_.login_delay_max);
}

json Core::connectionList() const {
  json list = json::array();
  for (const auto& [id, conn] : connections_) list.push_back(conn->describe());
  return list;
}

void Core::connectionClosed(std::uint64_t id) {
  if (connections_.erase(id) == 0) return;
  connection_count_ = connections_.size();
  if (!on_disconnect_) return;
  try {
    on_disconnect_(id);
  } catch (const std::exception& e) {
    spdlog::error("protocol: onDisconnect({}) threw: {}", id, e.what());
  }
}

void Core::shutdownOnIoThread() {
  error_code ignored;
  if (unix_acceptor_) unix_acceptor_->close(ignored);
  if (tcp_acceptor_) tcp_acceptor_->close(ignored);
  if (http_acceptor_) http_acceptor_->close(ignored);
  accept_retry_.cancel();
  auto open = connections_;  // close() erases from connections_
  for (auto& [id, conn] : open) conn->close("server stopping");
  work_.reset();
  io_.stop();
}

void Core::stop() {
  std::lock_guard lock(lifecycle_mutex_);
  if (stopped_) return;
  stopped_ = true;
  if (thread_.joinable()) {
    asio::post(io_, [this] { shutdownOnIoThread(); });
    thread_.join();
  } else {
    shutdownOnIoThread();
  }
  if (file_pool_) file_pool_->join();
  struct stat st {};
  // Unlink only our own file: a successor may already have replaced it.
  if (bound_ && ::lstat(options_.socket_path.c_str(), &st) == 0 && st.st_ino == socket_ino_ &&
      st.st_dev == socket_dev_)
    ::unlink(options_.socket_path.c_str());
  bound_ = false;
}

std::uint64_t Core::publish(const std::string& type, json fields) {
  json event = {{"jsonrpc", "2.0"}, {"method", "event"}};
  json& params = event["params"];
  if (fields.is_object()) {
    params = std::move(fields);
  } else {
    if (!fields.is_null()) spdlog::warn("protocol: event {} fields are not an object; sent without them", type);
    params = json::object();
  }
  params["type"] = type;

  std::vector<std::weak_ptr<Connection>> wake;
  std::uint64_t seq = 0;
  {
    std::lock_guard lock(events_mutex_);
    // seq, time, the history and the queues move together, so every
    // connection sees events in seq order and the history has no gaps.
    seq = ++seq_;
    params["seq"] = seq;
    params["time"] = isoUtc(std::chrono::system_clock::now());
    params["time_ns"] = monotonicNs();
    if (options_.event_history > 0) {
      history_.push_back(std::make_shared<const json>(params));
      while (history_.size() > options_.event_history) history_.pop_front();
    }
    std::shared_ptr<const std::string> line;  // serialised once, only if someone listens
    for (auto& sub : subscriptions_) {
      if (!sub->matches(type)) continue;
      if (!line) line = std::make_shared<const std::string>(toLine(event));
      sub->queue.push_back({seq, line});
      while (sub->queue.size() > options_.event_buffer) {
        sub->last_dropped_seq = sub->queue.front().seq;
        sub->queue.pop_front();
        ++sub->dropped;
        ++events_dropped_;
      }
      if (!sub->wake_pending) {
        sub->wake_pending = true;
        wake.push_back(sub->owner);
      }
    }
  }
  for (auto& w : wake)
    asio::post(io_, [w = std::move(w)] {
      if (auto conn = w.lock()) conn->flush();
    });
  return seq;
}

// {after_seq?: int >= 0, limit?: int >= 1, topics?: [prefix...]} ->
// {events: [...], last_seq, oldest_seq, truncated}: the kept events after
// after_seq that match the topics, the newest `limit` of them, oldest first.
json Core::history(const json& params) {
  auto bad = [](const char* field, const std::string& why) {
    return json{{"error", rpcError(kInvalidParams, "wrong_type", why, {{"field", field}})}};
  };
  for (const auto& [key, value] : params.items()) {
    if (key != "after_seq" && key != "limit" && key != "topics")
      return json{{"error", rpcError(kInvalidParams, "unknown_field",
                                     "events.history takes after_seq, limit and topics, not \"" + key + "\".",
                                     {{"field", key}})}};
  }
  std::uint64_t after = 0;
  if (auto it = params.find("after_seq"); it != params.end()) {
    // nlohmann parses a whole number >= 0 as unsigned (any size).
    if (!it->is_number_unsigned())
      return bad("after_seq", "\"after_seq\" must be a whole number >= 0 (an event's seq).");
    after = it->get<std::uint64_t>();
  }
  std::size_t limit = std::max<std::size_t>(options_.event_history, 1);
  if (auto it = params.find("limit"); it != params.end()) {
    if (!it->is_number_unsigned() || it->get<std::uint64_t>() < 1)
      return bad("limit", "\"limit\" must be a whole number >= 1.");
    limit = std::min<std::size_t>(limit, it->get<std::uint64_t>());
  }
  std::vector<std::string> topics;
  if (!parseTopics(params, topics)) return topicsError();
  if (!params.contains("topics")) topics.emplace_back();

  std::vector<std::shared_ptr<const json>> picked;
  std::uint64_t last = 0, oldest = 0;
  {
    std::lock_guard lock(events_mutex_);
    last = seq_;
    oldest = history_.empty() ? seq_ + 1 : (*history_.front())["seq"].get<std::uint64_t>();
    // Newest first, so `limit` keeps the most recent; reversed below.
    for (auto it = history_.rbegin(); it != history_.rend() && picked.size() < limit; ++it) {
      const json& ev = **it;
      if (ev["seq"].get<std::uint64_t>() <= after) break;
      const auto& type = ev["type"].get_ref<const std::string&>();
      if (std::any_of(topics.begin(), topics.end(), [&](const std::string& t) { return type.starts_with(t); }))
        picked.push_back(*it);
    }
  }
  json events = json::array();
  for (auto it = picked.rbegin(); it != picked.rend(); ++it) events.push_back(**it);
  // Something after after_seq is not in the answer: evicted from the ring
  // (oldest > after + 1) or cut by limit.
  const bool cut = picked.size() == limit && !picked.empty() &&
                   (*picked.back())["seq"].get<std::uint64_t>() > after + 1;
  const bool truncated = (after < last && oldest > after + 1) || cut;
  return {{"events", std::move(events)}, {"last_seq", last}, {"oldest_seq", oldest}, {"truncated", truncated},
          {"run_id", run_id_}};
}

}  // namespace detail

// ---- Server ----------------------------------------------------------------

struct Server::Impl : detail::Core {
  using Core::Core;
};

Server::Server(ServerOptions options) : impl_(std::make_shared<Impl>(std::move(options))) {}

Server::~Server() { stop(); }

void Server::addMethod(const std::string& name, Handler handler, bool mutating) {
  addMethod(name, std::move(handler), mutating ? Access::kChange : Access::kRead);
}

void Server::addMethod(const std::string& name, Handler handler, Access access) {
  if (name == detail::kSubscribe || name == detail::kUnsubscribe || name == detail::kLogin ||
      name == detail::kConnections || name == detail::kHistory) {
    spdlog::warn("protocol: {} is built in; not replaced", name);
    return;
  }
  std::lock_guard lock(impl_->methods_mutex_);
  impl_->methods_[name] = {std::make_shared<const Handler>(std::move(handler)), access};
}

const char* toString(Access a) {
  switch (a) {
    case Access::kRead: return "read";
    case Access::kChange: return "change";
    case Access::kControl: return "control";
  }
  return "control";
}

std::map<std::string, Access> Server::methodTable() const {
  std::map<std::string, Access> out;
  {
    std::lock_guard lock(impl_->methods_mutex_);
    for (const auto& [name, m] : impl_->methods_) out[name] = m.access;
  }
  for (auto builtin : {detail::kSubscribe, detail::kUnsubscribe, detail::kLogin, detail::kConnections, detail::kHistory})
    out[std::string(builtin)] = Access::kRead;
  return out;
}

std::vector<std::string> Server::operatorOnlyMethods() const {
  std::vector<std::string> out;
  {
    std::lock_guard lock(impl_->methods_mutex_);
    for (const auto& [name, m] : impl_->methods_)
      if (m.access != Access::kRead) out.push_back(name);
  }
  std::sort(out.begin(), out.end());
  return out;
}

void Server::setLockCheck(LockCheck check) { impl_->lock_check_ = std::move(check); }

void Server::onDisconnect(std::function<void(std::uint64_t)> f) { impl_->on_disconnect_ = std::move(f); }

Status Server::listen() { return impl_->listen(); }
void Server::start() { impl_->start(); }
void Server::stop() { impl_->stop(); }

std::uint64_t Server::publish(const std::string& type, nlohmann::json fields) {
  return impl_->publish(type, std::move(fields));
}

std::uint64_t Server::eventsDropped() const { return impl_->events_dropped_; }
std::uint64_t Server::slowClientsClosed() const { return impl_->slow_closed_; }
std::uint64_t Server::connectionsRefused() const { return impl_->refused_; }
std::uint64_t Server::loginsFailed() const { return impl_->logins_failed_; }
std::uint64_t Server::tokensReloaded() const { return impl_->tokens_reloaded_; }
std::size_t Server::connections() const { return impl_->connection_count_; }
const std::string& Server::socketPath() const { return impl_->options_.socket_path; }
std::string Server::tcpAddress() const { return impl_->tcp_address_; }
std::string Server::httpAddress() const { return impl_->http_address_; }

}  // namespace polarig::protocol
