// The JSON-RPC server: one asio I/O thread owns the acceptor and every
// connection; publish() and Reply reach it by posting. See server.h for the
// behaviour choices (framing limit, events.dropped, caps).
#include "polarig/protocol/server.h"

#include <fcntl.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <ctime>
#include <deque>
#include <filesystem>
#include <map>
#include <mutex>
#include <string_view>
#include <thread>
#include <unordered_map>
#include <utility>
#include <vector>

// GCC 12 reports a false "potential null pointer dereference" inside asio's
// scheduler once it is inlined here (-Wnull-dereference is a middle-end
// warning, so SYSTEM include does not silence it). Scoped to asio only.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wnull-dereference"
#include <boost/asio.hpp>
#pragma GCC diagnostic pop
#include <spdlog/spdlog.h>

#include "jsonrpc.h"
#include "polarig/common/clock.h"

namespace polarig::protocol {
namespace asio = boost::asio;
namespace {

using json = nlohmann::json;
using asio::local::stream_protocol;
using detail::errorResponse;
using detail::rpcError;
using detail::toLine;

constexpr std::size_t kReadChunk = 64 * 1024;
// A connection closed for a bad line gets this long to read its last error
// before the socket is closed anyway (a client that never reads must not
// keep it open).
constexpr auto kCloseGrace = std::chrono::seconds(2);
// accept() failing (EMFILE, ENFILE) must not spin the I/O thread.
constexpr auto kAcceptRetry = std::chrono::milliseconds(100);

constexpr std::string_view kSubscribe = "events.subscribe";
constexpr std::string_view kUnsubscribe = "events.unsubscribe";


std::int64_t monotonicNs() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

bool isBlank(std::string_view s) {
  return std::all_of(s.begin(), s.end(),
                     [](char c) { return c == ' ' || c == '\t' || c == '\r'; });
}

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

class Connection;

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
    return std::any_of(topics.begin(), topics.end(),
                       [&](const std::string& t) { return type.starts_with(t); });
  }
};

// Where answers go: a lone request's response, or one slot of a batch.
// Thread-bound (I/O thread).
class ResponseSink {
 public:
  virtual ~ResponseSink() = default;
  // nullopt: the slot was a notification and has nothing to say.
  virtual void deliver(std::size_t slot, std::optional<json> response) = 0;
};

// Everything the server is; Server::Impl is this. Public members because it
// is private to this file.
class Core : public std::enable_shared_from_this<Core> {
 public:
  explicit Core(ServerOptions options) : options_(std::move(options)), accept_retry_(io_) {
    options_.event_buffer = std::max<std::size_t>(options_.event_buffer, 1);
  }

  Status listen();
  void start();
  void stop();
  std::uint64_t publish(const std::string& type, json fields);

  void accept();
  void refuse(stream_protocol::socket socket);
  void connectionClosed(std::uint64_t id);
  void shutdownOnIoThread();

  struct Method {
    std::shared_ptr<const Handler> handler;
    bool mutating = false;
  };
  std::optional<Method> findMethod(const std::string& name) const {
    std::lock_guard lock(methods_mutex_);
    auto it = methods_.find(name);
    if (it == methods_.end()) return std::nullopt;
    return it->second;
  }

  ServerOptions options_;
  asio::io_context io_;
  std::optional<asio::executor_work_guard<asio::io_context::executor_type>> work_;
  std::optional<stream_protocol::acceptor> acceptor_;
  asio::steady_timer accept_retry_;
  std::thread thread_;
  std::mutex lifecycle_mutex_;  // start() / stop()
  bool stopped_ = false;
  bool bound_ = false;
  ino_t socket_ino_ = 0;  // to unlink only the file we created
  dev_t socket_dev_ = 0;

  mutable std::mutex methods_mutex_;
  std::unordered_map<std::string, Method> methods_;
  LockCheck lock_check_;                            // set before start()
  std::function<void(std::uint64_t)> on_disconnect_;  // set before start()

  // I/O thread only.
  std::map<std::uint64_t, std::shared_ptr<Connection>> connections_;
  std::uint64_t next_connection_ = 1;
  std::atomic<std::size_t> connection_count_{0};

  std::mutex events_mutex_;  // seq_, subscriptions_ and every Subscription
  std::uint64_t seq_ = 0;
  std::vector<std::shared_ptr<Subscription>> subscriptions_;

  std::atomic<std::uint64_t> events_dropped_{0};
  std::atomic<std::uint64_t> slow_closed_{0};
  std::atomic<std::uint64_t> refused_{0};
};

// Answers a request once from any thread by posting to the I/O thread.
// Without a sink (a notification) answers go nowhere.
class ReplyImpl final : public Reply {
 public:
  ReplyImpl(std::weak_ptr<Core> core, std::shared_ptr<ResponseSink> sink, std::size_t slot,
            json id, std::string method)
      : core_(std::move(core)), sink_(std::move(sink)), slot_(slot), id_(std::move(id)),
        method_(std::move(method)) {}

  ~ReplyImpl() override {
    if (answered_.exchange(true) || !sink_) return;
    spdlog::error("protocol: {} (id {}) was dropped without an answer", method_, id_.dump());
    send(errorResponse(id_, rpcError(detail::kInternalError, "unanswered",
                                     "The daemon dropped this request without answering (a bug); "
                                     "see its log.",
                                     {{"method", method_}})));
  }

  void result(json result) override {
    if (claim()) send(detail::resultResponse(id_, std::move(result)));
  }
  void error(const Error& e) override {
    if (claim()) send(errorResponse(id_, toRpcError(e)));
  }

 private:
  bool claim() {
    if (!answered_.exchange(true)) return true;
    spdlog::warn("protocol: {} (id {}) answered twice; the second answer is ignored", method_,
                 id_.dump());
    return false;
  }

  void send(json response) {
    if (!sink_) return;
    auto core = core_.lock();
    if (!core) return;  // the server is gone; nobody to answer
    if (core->io_.get_executor().running_in_this_thread()) {
      // Answered inside the handler: deliver now, so the connection's
      // pending-bytes backpressure sees it before the next line is read.
      auto sink = std::move(sink_);
      sink->deliver(slot_, std::move(response));
      return;
    }
    asio::post(core->io_, [sink = std::move(sink_), slot = slot_,
                           response = std::move(response)]() mutable {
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

// One client. Thread-bound (I/O thread), except that publish() touches its
// Subscription under the events mutex.
class Connection : public std::enable_shared_from_this<Connection> {
 public:
  Connection(Core& core, std::uint64_t id, stream_protocol::socket socket)
      : core_(core), id_(id), socket_(std::move(socket)), chunk_(kReadChunk),
        close_timer_(core.io_) {}

  void start();
  void sendResponse(std::string line);
  void flush();
  void close(std::string_view why);
  bool closed() const { return closed_; }

 private:
  void readMore();
  void onRead(const boost::system::error_code& ec, std::size_t n);
  void processLines();
  void handleLine(std::string_view line);
  void dispatch(const json& msg, const std::shared_ptr<ResponseSink>& sink, std::size_t slot);
  json subscribe(const json& params);
  json unsubscribe(const json& params);
  void onWritten(const boost::system::error_code& ec);
  void refuseLongLine();
  void closeAfterFlush();
  void dropSubscription();
  bool overPendingHalf() const { return pending_bytes_ > core_.options_.max_pending_bytes / 2; }

  Core& core_;
  const std::uint64_t id_;
  stream_protocol::socket socket_;
  std::vector<char> chunk_;
  std::string in_;             // bytes read and not yet consumed: at most one partial line
  std::size_t scan_from_ = 0;  // in_[0, scan_from_) is known to hold no '\n'
  bool reading_ = false;
  bool read_paused_ = false;   // too many unwritten responses; resumes as they drain
  bool closing_ = false;       // write what is queued, then close
  bool closed_ = false;

  std::shared_ptr<ResponseSink> single_sink_;
  std::shared_ptr<Subscription> subscription_;

  std::deque<std::string> responses_;
  std::size_t pending_bytes_ = 0;  // responses queued or being written
  bool writing_ = false;
  std::vector<std::string> inflight_responses_;
  std::size_t inflight_response_bytes_ = 0;
  std::string inflight_notice_;
  std::vector<std::shared_ptr<const std::string>> inflight_events_;
  std::vector<asio::const_buffer> buffers_;
  asio::steady_timer close_timer_;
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
  BatchSink(std::weak_ptr<Connection> conn, std::size_t n)
      : conn_(std::move(conn)), slots_(n), remaining_(n) {}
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

// ---- Connection ------------------------------------------------------------

void Connection::start() {
  single_sink_ = std::make_shared<SingleSink>(weak_from_this());
  readMore();
}

void Connection::readMore() {
  if (closed_ || closing_ || reading_ || read_paused_) return;
  // Never hold more than one line's limit plus its '\n': a line that has not
  // ended by then is refused without reading the rest of it.
  const std::size_t limit = core_.options_.max_line_bytes + 1;
  const std::size_t room = limit > in_.size() ? limit - in_.size() : 0;
  if (room == 0) return;  // processLines() has already refused the line
  reading_ = true;
  socket_.async_read_some(asio::buffer(chunk_.data(), std::min(room, chunk_.size())),
                          [self = shared_from_this()](const boost::system::error_code& ec, std::size_t n) {
                            self->onRead(ec, n);
                          });
}

void Connection::onRead(const boost::system::error_code& ec, std::size_t n) {
  reading_ = false;
  if (closed_) return;
  if (ec) {
    // EOF or reset, possibly mid-line: the partial line is simply discarded.
    close(ec == asio::error::eof ? "closed by the client" : ec.message());
    return;
  }
  in_.append(chunk_.data(), n);
  processLines();
}

void Connection::processLines() {
  std::size_t start = 0;
  bool found_all = true;  // stopped because no '\n' is left (not paused/closed)
  while (!closed_ && !closing_) {
    if (overPendingHalf()) {
      read_paused_ = true;
      found_all = false;
      break;
    }
    const std::size_t nl = in_.find('\n', std::max(start, scan_from_));
    if (nl == std::string::npos) break;
    const std::string_view line(in_.data() + start, nl - start);
    start = nl + 1;
    scan_from_ = 0;
    if (line.size() > core_.options_.max_line_bytes) {
      // Unreachable while reads stop at the limit; kept so the rule holds alone.
      refuseLongLine();
      return;
    }
    handleLine(line);
  }
  if (closed_) return;
  in_.erase(0, start);
  // A 1 MiB line once must not pin 1 MiB per idle connection for ever.
  if (in_.empty() && in_.capacity() > 4 * kReadChunk) in_.shrink_to_fit();
  scan_from_ = found_all ? in_.size() : 0;
  if (!closing_ && in_.size() > core_.options_.max_line_bytes &&
      in_.find('\n') == std::string::npos) {
    refuseLongLine();
    return;
  }
  readMore();
}

void Connection::refuseLongLine() {
  spdlog::warn("protocol: connection {} sent a line over {} bytes; closing it", id_,
               core_.options_.max_line_bytes);
  in_.clear();
  in_.shrink_to_fit();
  sendResponse(toLine(errorResponse(
      nullptr, rpcError(detail::kInvalidRequest, "message_too_large",
                        "Message longer than " + std::to_string(core_.options_.max_line_bytes) +
                            " bytes; the connection is closed."))));
  closeAfterFlush();
}

void Connection::handleLine(std::string_view line) {
  if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
  if (isBlank(line)) return;
  json msg = json::parse(line.begin(), line.end(), nullptr, /*allow_exceptions=*/false);
  if (msg.is_discarded()) {
    single_sink_->deliver(0, errorResponse(nullptr, rpcError(detail::kParseError, "invalid_json",
                                                             "The line is not valid JSON.")));
    return;
  }
  if (msg.is_array()) {
    if (msg.empty()) {
      single_sink_->deliver(0, errorResponse(nullptr, rpcError(detail::kInvalidRequest,
                                                               "not_jsonrpc", "Empty batch.")));
      return;
    }
    auto batch = std::make_shared<BatchSink>(weak_from_this(), msg.size());
    for (std::size_t i = 0; i < msg.size(); ++i) dispatch(msg[i], batch, i);
    return;
  }
  dispatch(msg, single_sink_, 0);
}

void Connection::dispatch(const json& msg, const std::shared_ptr<ResponseSink>& sink,
                          std::size_t slot) {
  // Invalid requests are always answered (id null unless it was usable);
  // errors about a valid notification are not (JSON-RPC 2.0 section 4.1).
  auto invalid = [&](const json& id, const std::string& message) {
    sink->deliver(slot, errorResponse(id, rpcError(detail::kInvalidRequest, "not_jsonrpc", message)));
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
    sink->deliver(slot, has_id ? std::optional<json>(errorResponse(id, std::move(error)))
                               : std::nullopt);
  };

  static const json kNoParams = json::object();
  const json* params = &kNoParams;
  if (auto pit = msg.find("params"); pit != msg.end()) {
    if (pit->is_array())
      return answerError(rpcError(detail::kInvalidParams, "wrong_type",
                                  "Params must be named (a JSON object), not an array.",
                                  {{"field", "params"}}));
    if (!pit->is_object()) return invalid(id, "\"params\" must be an object.");
    params = &*pit;
  }

  if (method == kSubscribe || method == kUnsubscribe) {
    json result = method == kSubscribe ? subscribe(*params) : unsubscribe(*params);
    if (result.contains("error")) return answerError(std::move(result["error"]));
    sink->deliver(slot, has_id ? std::optional<json>(detail::resultResponse(id, std::move(result)))
                               : std::nullopt);
    return;
  }

  auto m = core_.findMethod(method);
  if (!m)
    return answerError(rpcError(detail::kMethodNotFound, "unknown_method",
                                "Unknown method \"" + method + "\".", {{"method", method}}));

  if (m->mutating && core_.lock_check_) {
    std::optional<Error> refused;
    try {
      refused = core_.lock_check_(*params);
    } catch (const std::exception& e) {
      spdlog::error("protocol: lock check for {} threw: {}", method, e.what());
      refused = makeError(ErrorCode::Internal, "internal", "Lock check failed; see the daemon log.");
    }
    if (refused) return answerError(toRpcError(*refused));
  }

  auto reply = std::make_shared<ReplyImpl>(core_.weak_from_this(), has_id ? sink : nullptr, slot,
                                           id, method);
  // A notification's batch slot is settled now; its handler still runs.
  if (!has_id) sink->deliver(slot, std::nullopt);
  std::weak_ptr<Reply> weak_reply = reply;
  Call call{id_, method, *params, std::move(reply)};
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
  return {{"error", rpcError(detail::kInvalidParams, "wrong_type", "\"topics\" must be an array of strings.",
                             {{"field", "topics"}})}};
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
  if (pending_bytes_ > 0 && pending_bytes_ + line.size() > core_.options_.max_pending_bytes) {
    ++core_.slow_closed_;
    spdlog::warn("protocol: connection {} does not read its responses ({} bytes waiting); closing it",
                 id_, pending_bytes_);
    close("too many unread responses");
    return;
  }
  pending_bytes_ += line.size();
  responses_.push_back(std::move(line));
  flush();
}

void Connection::flush() {
  if (writing_ || closed_) return;
  buffers_.clear();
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
    buffers_.push_back(asio::buffer(r));
    inflight_response_bytes_ += r.size();
  }
  if (dropped > 0) {
    // No new seq (it would be a gap on every other connection): it carries
    // the last dropped seq, so seq never goes backwards on this connection.
    const auto now = std::chrono::system_clock::now();
    inflight_notice_ = toLine({{"jsonrpc", "2.0"},
                               {"method", "event"},
                               {"params",
                                {{"seq", last_dropped},
                                 {"time", isoUtc(now)},
                                 {"time_ns", monotonicNs()},
                                 {"type", "events.dropped"},
                                 {"count", dropped},
                                 {"last_seq", last_dropped}}}});
    buffers_.push_back(asio::buffer(inflight_notice_));
  }
  for (auto& e : events) {
    inflight_events_.push_back(std::move(e.line));
    buffers_.push_back(asio::buffer(*inflight_events_.back()));
  }
  if (buffers_.empty()) {
    if (closing_) close("closed after its last response");
    return;
  }
  writing_ = true;
  asio::async_write(socket_, buffers_,
                    [self = shared_from_this()](const boost::system::error_code& ec, std::size_t) {
                      self->onWritten(ec);
                    });
}

void Connection::onWritten(const boost::system::error_code& ec) {
  writing_ = false;
  pending_bytes_ -= inflight_response_bytes_;
  inflight_response_bytes_ = 0;
  inflight_responses_.clear();
  inflight_events_.clear();
  inflight_notice_.clear();
  if (closed_) return;
  if (ec) {
    // EPIPE / ECONNRESET: the client went away mid-write. Only it is affected.
    close(ec.message());
    return;
  }
  if (read_paused_ && !overPendingHalf()) {
    read_paused_ = false;
    processLines();
    if (closed_) return;
  }
  flush();
}

void Connection::closeAfterFlush() {
  if (closing_ || closed_) return;
  closing_ = true;
  dropSubscription();
  close_timer_.expires_after(kCloseGrace);
  close_timer_.async_wait([self = shared_from_this()](const boost::system::error_code& ec) {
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
  spdlog::debug("protocol: connection {} closed: {}", id_, why);
  dropSubscription();
  boost::system::error_code ignored;
  close_timer_.cancel();
  socket_.shutdown(asio::socket_base::shutdown_both, ignored);
  socket_.close(ignored);
  responses_.clear();
  core_.connectionClosed(id_);
}

// ---- Core ------------------------------------------------------------------

Status Core::listen() {
  const std::string& path = options_.socket_path;
  if (path.empty()) return paramError("socket_path", "missing", "No socket path given.");
  if (path.size() >= sizeof(sockaddr_un::sun_path))
    return paramError("socket_path", "too_long",
                      "Socket path " + path + " is longer than " +
                          std::to_string(sizeof(sockaddr_un::sun_path) - 1) + " bytes.");
  if (acceptor_) return makeError(ErrorCode::NotAllowed, "already_listening", "Already listening.");

  namespace fs = std::filesystem;
  const fs::path parent = fs::path(path).parent_path();
  if (!parent.empty()) {
    std::error_code ec;
    if (fs::create_directories(parent, ec))
      fs::permissions(parent, fs::perms(0755), ec);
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

  boost::system::error_code ec;
  stream_protocol::acceptor acceptor(io_);
  acceptor.open(stream_protocol(), ec);
  if (!ec) setCloexec(acceptor.native_handle());
  if (!ec) acceptor.bind(stream_protocol::endpoint(path), ec);
  if (ec == asio::error::address_in_use)
    return makeError(ErrorCode::NotAllowed, "socket_in_use",
                     "another polarigd is running on " + path + "; stop it or choose another --socket.");
  if (ec)
    return makeError(ErrorCode::Storage, "io_error",
                     "Cannot bind the socket " + path + ": " + ec.message() + ".");
  // Before listen(), so nobody connects while the mode is still the umask's.
  if (::chmod(path.c_str(), 0660) != 0) {
    const int err = errno;
    ::unlink(path.c_str());
    return makeError(ErrorCode::Storage, "io_error",
                     "Cannot set mode 0660 on " + path + ": " + std::strerror(err) + ".");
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
    return makeError(ErrorCode::Storage, "io_error",
                     "Cannot listen on " + path + ": " + ec.message() + ".");
  }
  acceptor_.emplace(std::move(acceptor));
  spdlog::info("protocol: listening on {}", path);
  return {};
}

void Core::start() {
  std::lock_guard lock(lifecycle_mutex_);
  if (!acceptor_ || thread_.joinable() || stopped_) return;
  work_.emplace(io_.get_executor());
  accept();
  thread_ = std::thread([this] {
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

void Core::accept() {
  acceptor_->async_accept([this](const boost::system::error_code& ec, stream_protocol::socket socket) {
    if (ec == asio::error::operation_aborted || !acceptor_->is_open()) return;
    if (ec) {
      spdlog::warn("protocol: accept failed: {}; retrying", ec.message());
      accept_retry_.expires_after(kAcceptRetry);
      accept_retry_.async_wait([this](const boost::system::error_code& wait_ec) {
        if (!wait_ec) accept();
      });
      return;
    }
    setCloexec(socket.native_handle());
    if (connections_.size() >= options_.max_connections) {
      refuse(std::move(socket));
    } else {
      const std::uint64_t id = next_connection_++;
      auto conn = std::make_shared<Connection>(*this, id, std::move(socket));
      connections_.emplace(id, conn);
      connection_count_ = connections_.size();
      spdlog::debug("protocol: connection {} opened", id);
      conn->start();
    }
    accept();
  });
}

void Core::refuse(stream_protocol::socket socket) {
  ++refused_;
  spdlog::warn("protocol: refusing a connection: {} already open", options_.max_connections);
  const std::string line = toLine(errorResponse(
      nullptr, rpcError(detail::kNotAllowed, "too_many_connections",
                        "Too many clients are connected (" + std::to_string(options_.max_connections) +
                            "); close one and try again.")));
  // Best effort and never blocking: the line fits any socket buffer.
  [[maybe_unused]] const auto sent =
      ::send(socket.native_handle(), line.data(), line.size(), MSG_NOSIGNAL | MSG_DONTWAIT);
  boost::system::error_code ignored;
  socket.close(ignored);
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
  boost::system::error_code ignored;
  if (acceptor_) acceptor_->close(ignored);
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
    if (!fields.is_null())
      spdlog::warn("protocol: event {} fields are not an object; sent without them", type);
    params = json::object();
  }
  params["type"] = type;

  std::vector<std::weak_ptr<Connection>> wake;
  std::uint64_t seq = 0;
  {
    std::lock_guard lock(events_mutex_);
    // seq, time and the queues move together, so every connection sees
    // events in seq order.
    seq = ++seq_;
    std::shared_ptr<const std::string> line;  // serialised once, only if someone listens
    for (auto& sub : subscriptions_) {
      if (!sub->matches(type)) continue;
      if (!line) {
        params["seq"] = seq;
        params["time"] = isoUtc(std::chrono::system_clock::now());
        params["time_ns"] = monotonicNs();
        line = std::make_shared<const std::string>(toLine(event));
      }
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

}  // namespace

// ---- Server ----------------------------------------------------------------

struct Server::Impl : Core {
  using Core::Core;
};

Server::Server(ServerOptions options) : impl_(std::make_shared<Impl>(std::move(options))) {}

Server::~Server() { stop(); }

void Server::addMethod(const std::string& name, Handler handler, bool mutating) {
  if (name == kSubscribe || name == kUnsubscribe) {
    spdlog::warn("protocol: {} is built in; not replaced", name);
    return;
  }
  std::lock_guard lock(impl_->methods_mutex_);
  impl_->methods_[name] = {std::make_shared<const Handler>(std::move(handler)), mutating};
}

void Server::setLockCheck(LockCheck check) { impl_->lock_check_ = std::move(check); }

void Server::onDisconnect(std::function<void(std::uint64_t)> f) {
  impl_->on_disconnect_ = std::move(f);
}

Status Server::listen() { return impl_->listen(); }
void Server::start() { impl_->start(); }
void Server::stop() { impl_->stop(); }

std::uint64_t Server::publish(const std::string& type, nlohmann::json fields) {
  return impl_->publish(type, std::move(fields));
}

std::uint64_t Server::eventsDropped() const { return impl_->events_dropped_; }
std::uint64_t Server::slowClientsClosed() const { return impl_->slow_closed_; }
std::uint64_t Server::connectionsRefused() const { return impl_->refused_; }
std::size_t Server::connections() const { return impl_->connection_count_; }
const std::string& Server::socketPath() const { return impl_->options_.socket_path; }

}  // namespace polarig::protocol
