// The HTTP listener (Boost.Beast): the console's static files at /, take
// files at /files (token required), and JSON-RPC over a WebSocket at /rpc,
// one message per text frame, as a Connection like any other. File work
// (path checks, stat, open, previews) runs on the server's small file
// worker pool; the I/O thread only parses requests and writes answers, a
// file's bytes in Beast's chunks.
#include <spdlog/spdlog.h>

#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wnull-dereference"
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>
#pragma GCC diagnostic pop

#include "core.h"
#include "files.h"
#include "jsonrpc.h"

namespace polarig::protocol::detail {
namespace {

namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
using tcp = asio::ip::tcp;
namespace fs = std::filesystem;

using Request = http::request<http::string_body>;

constexpr std::uint64_t kMaxBodyBytes = 16 * 1024;  // GET and HEAD only: nothing of use comes in a body
constexpr std::size_t kWsReadChunk = 64 * 1024;
// A frame announcing more than this is cut at once (1009) without a JSON answer.
constexpr std::size_t kWsHardLimitFactor = 4;
constexpr auto kWsIdleTimeout = std::chrono::seconds(30);  // then a ping; another 30 s of silence closes
constexpr int kDefaultPreviewSize = 256;
constexpr char kServerName[] = "polarigd";

std::string_view bearerToken(const Request& req) {
  auto it = req.find(http::field::authorization);
  if (it == req.end()) return {};
  std::string_view v(it->value().data(), it->value().size());
  constexpr std::string_view kBearer = "Bearer ";
  if (v.size() <= kBearer.size() || v.substr(0, kBearer.size()) != kBearer) return {};
  return v.substr(kBearer.size());
}

bool isImage(const fs::path& p) {
  std::string ext = p.extension().string();
  for (auto& c : ext) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return ext == ".pgm" || ext == ".ppm" || ext == ".png" || ext == ".tif" || ext == ".tiff" || ext == ".jpg" ||
         ext == ".jpeg" || ext == ".exr";
}

// What a file job answers, built on a file worker and written on the I/O thread.
struct FileAnswer {
  http::status status = http::status::ok;
  std::string content_type = "text/plain; charset=utf-8";
  std::string body;  // errors, previews, the missing-console page
  std::optional<http::file_body::value_type> file;
  std::string etag, last_modified, cache_control = "no-cache";
  std::uint64_t size = 0;
};

FileAnswer plain(http::status s, std::string text) {
  FileAnswer a;
  a.status = s;
  a.body = std::move(text) + "\n";
  a.cache_control = "no-store";
  return a;
}

struct FileJob {
  fs::path root;
  std::string encoded;  // the path below the prefix
  std::string query;
  bool head = false;
  bool console = false;  // "/" and its files, not /files
  std::string if_none_match, if_modified_since;
  int max_preview = 2048;
};

bool etagMatches(std::string_view header, const std::string& etag) {
  if (header == "*") return true;
  std::size_t pos = 0;
  while (pos < header.size()) {
    const std::size_t comma = header.find(',', pos);
    std::string_view one = header.substr(pos, comma == std::string_view::npos ? header.npos : comma - pos);
    while (!one.empty() && one.front() == ' ') one.remove_prefix(1);
    while (!one.empty() && one.back() == ' ') one.remove_suffix(1);
    if (one.starts_with("W/")) one.remove_prefix(2);
    if (one == etag) return true;
    if (comma == std::string_view::npos) break;
    pos = comma + 1;
  }
  return false;
}

FileAnswer runFileJob(const FileJob& job) {
  if (job.console) {
    std::error_code ec;
    if (!fs::is_directory(job.root, ec)) {
      FileAnswer a = plain(http::status::not_found, {});
      a.content_type = "text/html; charset=utf-8";
      a.body =
          "<!doctype html><meta charset=utf-8><title>polarigd</title>"
          "<h1>The operator console is not installed</h1>"
          "<p>polarigd serves the console from a directory that does not exist on this machine. "
          "Set <code>server.console_dir</code> in the rig config, or install the polarig package that "
          "ships it. The JSON-RPC WebSocket at <code>/rpc</code> works without it.</p>\n";
      return a;
    }
  }
  Resolved r = resolveUnder(job.root, job.encoded);
  if (r.status != 200)
    return plain(r.status == 400 ? http::status::bad_request : http::status::not_found,
                 r.status == 400 ? "Bad path: " + r.reason + "." : "Not found.");

  std::string variant;
  std::string format;
  int size = kDefaultPreviewSize;
  if (auto p = queryParam(job.query, "preview")) {
    format = *p == "jpg" ? "jpeg" : *p;
    if (format != "png" && format != "jpeg")
      return plain(http::status::bad_request, "preview must be png or jpeg.");
    if (!isImage(r.file)) return plain(http::status::bad_request, "This file is not an image; no preview.");
    if (auto s = queryParam(job.query, "size")) {
      char* end = nullptr;
      const long v = std::strtol(s->c_str(), &end, 10);
      if (s->empty() || *end != '\0' || v < 16 || v > job.max_preview)
        return plain(http::status::bad_request,
                     "size must be a whole number from 16 to " + std::to_string(job.max_preview) + ".");
      size = static_cast<int>(v);
    }
    variant = format + std::to_string(size);
  }

  FileAnswer a;
  a.etag = etagFor(r, variant);
  a.last_modified = httpDate(r.mtime_ns);
  a.cache_control = "no-cache";  // revalidate: take.json and qc change while a session runs
  const bool not_modified = !job.if_none_match.empty()
                                ? etagMatches(job.if_none_match, a.etag)
                                : (!job.if_modified_since.empty() && [&] {
                                    const auto since = parseHttpDate(job.if_modified_since);
                                    return since && *since >= r.mtime_ns / 1'000'000'000;
                                  }());
  if (not_modified) {
    a.status = http::status::not_modified;
    a.content_type.clear();
    return a;
  }
  if (!format.empty()) {
    Preview p = cachedPreview(r.file, a.etag, format, size);
    if (p.bytes.empty()) return plain(http::status::unsupported_media_type, "No preview: " + p.error + ".");
    a.content_type = format == "png" ? "image/png" : "image/jpeg";
    a.size = p.bytes.size();
    if (!job.head) a.body = std::move(p.bytes);
    return a;
  }
  a.content_type = contentTypeFor(r.file);
  a.size = r.size;
  if (!job.head) {
    beast::error_code ec;
    http::file_body::value_type body;
    body.open(r.file.c_str(), beast::file_mode::scan, ec);
    if (ec) return plain(http::status::not_found, "Not found.");
    a.size = body.size();
    a.file.emplace(std::move(body));
  }
  return a;
}

// ---- WebSocket -------------------------------------------------------------

class WsConnection final : public Connection {
 public:
  WsConnection(Core& core, beast::tcp_stream stream, std::shared_ptr<ListenerSlot> slot, Role role,
               std::string peer)
      : Connection(core, core.nextConnectionId(), std::move(slot), role, std::move(peer)), ws_(std::move(stream)) {}

  void accept(Request req) {
    beast::get_lowest_layer(ws_).expires_never();  // the websocket's own timeouts below
    websocket::stream_base::timeout t = websocket::stream_base::timeout::suggested(beast::role_type::server);
    t.handshake_timeout = std::chrono::seconds(10);
    t.idle_timeout = kWsIdleTimeout;
    t.keep_alive_pings = true;
    ws_.set_option(t);
    ws_.set_option(websocket::stream_base::decorator(
        [](websocket::response_type& res) { res.set(http::field::server, kServerName); }));
    ws_.read_message_max(maxMessageBytes() * kWsHardLimitFactor);
    auto self = std::static_pointer_cast<WsConnection>(shared_from_this());
    ws_.async_accept(req, [self](const beast::error_code& ec) {
      if (ec) {
        spdlog::debug("protocol: websocket handshake failed: {}", ec.message());
        return;
      }
      self->core_.adopt(self);
    });
  }

 protected:
  void startTransport() override { readMore(); }
  void pumpInput() override { readMore(); }
  const char* transportName() const override { return "websocket"; }

  void writeMessages(const std::vector<std::string_view>& messages) override {
    messages_ = messages;
    next_ = 0;
    writeNext();
  }

  void closeTransport() override {
    auto& socket = beast::get_lowest_layer(ws_).socket();
    if (!ws_.is_open() || writing_frame_) {
      beast::error_code ignored;
      socket.shutdown(tcp::socket::shutdown_both, ignored);
      socket.close(ignored);
      return;
    }
    // A close frame the browser can show (1008 policy, 1009 too big), then
    // the socket goes whatever the peer does.
    beast::get_lowest_layer(ws_).expires_after(kCloseGrace);
    ws_.async_close(close_code_, [self = shared_from_this(), this](const beast::error_code&) {
      beast::error_code ignored;
      beast::get_lowest_layer(ws_).socket().close(ignored);
    });
  }

 private:
  void readMore() {
    if (inputBlocked() || reading_) return;
    reading_ = true;
    ws_.async_read_some(in_, kWsReadChunk,
                        [self = std::static_pointer_cast<WsConnection>(shared_from_this())](
                            const beast::error_code& ec, std::size_t) { self->onRead(ec); });
  }

  void onRead(const beast::error_code& ec) {
    reading_ = false;
    if (closed_) return;
    if (ec) {
      if (ec == websocket::error::message_too_big)
        spdlog::warn("protocol: websocket connection {} announced a frame over {} bytes; closed (1009)", id_,
                     maxMessageBytes() * kWsHardLimitFactor);
      close(ec == websocket::error::closed ? "closed by the client" : ec.message());
      return;
    }
    if (in_.size() > maxMessageBytes()) {
      in_.clear();
      in_.shrink_to_fit();
      close_code_ = websocket::close_code::too_big;
      refuseTooLarge();
      return;
    }
    if (!ws_.is_message_done()) return readMore();
    const bool text = ws_.got_text();
    std::string message = beast::buffers_to_string(in_.data());
    in_.clear();
    if (in_.capacity() > 4 * kWsReadChunk) in_.shrink_to_fit();
    if (!text) {
      sendResponse(toLine(errorResponse(
          nullptr, rpcError(kInvalidRequest, "not_jsonrpc", "Send JSON-RPC messages as text frames, not binary."))));
    } else {
      handleMessage(message);
    }
    readMore();
  }

  void writeNext() {
    if (next_ == messages_.size() || closed_) {
      writing_frame_ = false;
      return onWritten({});
    }
    std::string_view m = messages_[next_++];
    if (!m.empty() && m.back() == '\n') m.remove_suffix(1);  // the frame is the message
    writing_frame_ = true;
    ws_.text(true);
    ws_.async_write(asio::buffer(m.data(), m.size()),
                    [self = std::static_pointer_cast<WsConnection>(shared_from_this())](
                        const beast::error_code& ec, std::size_t) {
                      self->writing_frame_ = false;
                      if (ec) return self->onWritten(ec);
                      self->writeNext();
                    });
  }

  websocket::stream<beast::tcp_stream> ws_;
  beast::flat_buffer in_;
  bool reading_ = false;
  bool writing_frame_ = false;
  std::vector<std::string_view> messages_;
  std::size_t next_ = 0;
  websocket::close_code close_code_ = websocket::close_code::policy_error;
};

// ---- HTTP ------------------------------------------------------------------

class HttpSession : public std::enable_shared_from_this<HttpSession> {
 public:
  HttpSession(Core& core, tcp::socket socket, std::shared_ptr<ListenerSlot> slot, std::string peer)
      : core_(core), stream_(std::move(socket)), slot_(std::move(slot)), peer_(std::move(peer)) {}

  void start() { read(); }

 private:
  void read() {
    parser_.emplace();
    parser_->header_limit(static_cast<std::uint32_t>(core_.options_.max_header_bytes));
    parser_->body_limit(kMaxBodyBytes);
    stream_.expires_after(core_.options_.http_idle_timeout);
    http::async_read(stream_, buffer_, *parser_,
                     [self = shared_from_this()](const beast::error_code& ec, std::size_t) { self->onRead(ec); });
  }

  void onRead(const beast::error_code& ec) {
    if (ec == http::error::header_limit) {
      spdlog::warn("protocol: http request from {} with headers over {} bytes; refused (431)", peer_,
                   core_.options_.max_header_bytes);
      return sendPlain(http::status::request_header_fields_too_large, 11, false,
                       "Request headers over " + std::to_string(core_.options_.max_header_bytes) + " bytes.");
    }
    if (ec == http::error::body_limit)
      return sendPlain(http::status::payload_too_large, 11, false, "polarigd takes no request bodies.");
    if (ec == http::error::end_of_stream) return shutdown();
    if (ec) {
      if (ec != beast::error::timeout && ec != asio::error::operation_aborted && ec != asio::error::connection_reset)
        spdlog::debug("protocol: http read from {}: {}", peer_, ec.message());
      if (ec != beast::error::timeout && ec != asio::error::operation_aborted && ec != asio::error::eof &&
          ec != asio::error::connection_reset)
        return sendPlain(http::status::bad_request, 11, false, "Malformed HTTP request.");
      return shutdown();
    }
    handle(parser_->release());
  }

  void handle(Request req) {
    const std::string_view target(req.target().data(), req.target().size());
    const auto qmark = target.find('?');
    const std::string_view path = target.substr(0, qmark);
    const std::string_view query = qmark == std::string_view::npos ? std::string_view() : target.substr(qmark + 1);
    const unsigned version = req.version();
    const bool keep_alive = req.keep_alive();

    if (path == "/rpc") {
      if (websocket::is_upgrade(req)) return upgrade(std::move(req));
      return sendPlain(http::status::upgrade_required, version, keep_alive,
                       "/rpc speaks JSON-RPC over a WebSocket (one message per text frame).");
    }
    if (req.method() != http::verb::get && req.method() != http::verb::head)
      return sendPlain(http::status::method_not_allowed, version, keep_alive,
                       "polarigd serves files read-only: GET and HEAD only.");

    FileJob job;
    job.query = std::string(query);
    job.head = req.method() == http::verb::head;
    job.max_preview = core_.options_.max_preview_size;
    if (auto it = req.find(http::field::if_none_match); it != req.end()) job.if_none_match = std::string(it->value());
    if (auto it = req.find(http::field::if_modified_since); it != req.end())
      job.if_modified_since = std::string(it->value());

    if (path.starts_with("/files/") || path == "/files") {
      const FilesAuth auth = authorizeFiles(req, query);
      if (auth != FilesAuth::kOk) {
        auto refuse = [self = shared_from_this(), version, keep_alive] {
          http::response<http::string_body> res{http::status::unauthorized, version};
          res.set(http::field::www_authenticate, "Bearer realm=\"polarig\"");
          self->sendString(std::move(res), keep_alive,
                           "A token is needed: Authorization: Bearer <token>, a token cookie or ?token=.");
        };
        if (auth == FilesAuth::kMissing) return refuse();
        // A wrong token is answered as late as a wrong auth.login.
        auto timer = std::make_shared<asio::steady_timer>(stream_.get_executor(),
                                                          core_.loginDelay(core_.noteLoginFailure(peer_)));
        timer->async_wait([timer, refuse](const beast::error_code&) { refuse(); });
        return;
      }
      job.root = core_.options_.files_root;
      job.encoded = path.size() > 7 ? std::string(path.substr(7)) : std::string();
    } else {
      job.console = true;
      job.root = core_.options_.console_dir;
      job.encoded = path == "/" ? std::string("index.html") : std::string(path.substr(1));
    }
    if (job.encoded.empty()) return sendPlain(http::status::not_found, version, keep_alive, "Not found.");
    if (core_.file_jobs_ >= core_.options_.max_file_jobs) {
      http::response<http::string_body> res{http::status::service_unavailable, version};
      res.set(http::field::retry_after, "1");
      return sendString(std::move(res), keep_alive, "Busy serving files; try again in a moment.");
    }
    ++core_.file_jobs_;
    asio::post(*core_.file_pool_, [self = shared_from_this(), job = std::move(job), version, keep_alive] {
      lowerThisThreadPriority();
      auto answer = std::make_shared<FileAnswer>(runFileJob(job));
      asio::post(self->stream_.get_executor(), [self, answer, version, keep_alive] {
        --self->core_.file_jobs_;
        self->sendFile(std::move(*answer), version, keep_alive);
      });
    });
  }

  enum class FilesAuth { kOk, kMissing, kWrong };
  // Bearer header, then the `token` cookie, then ?token= (docs/protocol.md).
  FilesAuth authorizeFiles(const Request& req, std::string_view query) const {
    std::string token(bearerToken(req));
    if (token.empty())
      if (auto it = req.find(http::field::cookie); it != req.end())
        token = cookieValue(std::string_view(it->value().data(), it->value().size()), "token").value_or("");
    if (token.empty()) token = queryParam(query, "token").value_or("");
    if (token.empty()) return FilesAuth::kMissing;
    if (core_.checkToken(token)) return FilesAuth::kOk;
    ++core_.logins_failed_;
    return FilesAuth::kWrong;
  }

  void upgrade(Request req) {
    Role role = Role::kNone;
    const std::string_view bearer = bearerToken(req);
    if (!bearer.empty()) {
      const auto r = core_.checkToken(bearer);
      if (!r) {
        // The same slow-down as a wrong auth.login, then 401.
        ++core_.logins_failed_;
        const auto delay = core_.loginDelay(core_.noteLoginFailure(peer_));
        spdlog::warn("protocol: websocket upgrade from {} with a wrong bearer token; 401 in {} ms", peer_,
                     delay.count());
        auto timer = std::make_shared<asio::steady_timer>(stream_.get_executor(), delay);
        const unsigned version = req.version();
        timer->async_wait([self = shared_from_this(), timer, version](const beast::error_code&) {
          http::response<http::string_body> res{http::status::unauthorized, version};
          res.set(http::field::www_authenticate, "Bearer realm=\"polarig\"");
          self->sendString(std::move(res), false, "That token is not valid here.");
        });
        return;
      }
      role = *r;
    }
    auto conn = std::make_shared<WsConnection>(core_, std::move(stream_), std::move(slot_), role, peer_);
    conn->accept(std::move(req));
  }

  void sendPlain(http::status status, unsigned version, bool keep_alive, std::string text) {
    sendString(http::response<http::string_body>{status, version}, keep_alive, std::move(text));
  }

  void sendString(http::response<http::string_body> res, bool keep_alive, std::string text) {
    res.set(http::field::content_type, "text/plain; charset=utf-8");
    res.set(http::field::cache_control, "no-store");
    res.body() = std::move(text) + "\n";
    res.keep_alive(keep_alive);
    res.prepare_payload();
    write(std::move(res));
  }

  void sendFile(FileAnswer a, unsigned version, bool keep_alive) {
    auto common = [&](auto& res) {
      if (!a.content_type.empty()) res.set(http::field::content_type, a.content_type);
      if (!a.etag.empty()) res.set(http::field::etag, a.etag);
      if (!a.last_modified.empty()) res.set(http::field::last_modified, a.last_modified);
      res.set(http::field::cache_control, a.cache_control);
      res.keep_alive(keep_alive);
    };
    if (a.file) {
      http::response<http::file_body> res{a.status, version};
      common(res);
      res.body() = std::move(*a.file);
      res.prepare_payload();
      return write(std::move(res));
    }
    if (a.status == http::status::not_modified || (a.body.empty() && a.size > 0)) {
      // 304, or HEAD: the headers of the answer, no body.
      http::response<http::empty_body> res{a.status, version};
      common(res);
      if (a.status != http::status::not_modified) res.content_length(a.size);
      return write(std::move(res));
    }
    http::response<http::string_body> res{a.status, version};
    common(res);
    res.body() = std::move(a.body);
    res.prepare_payload();
    write(std::move(res));
  }

  template <typename Body>
  void write(http::response<Body>&& res) {
    res.set(http::field::server, kServerName);
    res.set("X-Content-Type-Options", "nosniff");
    res.set("Referrer-Policy", "no-referrer");  // a ?token= must not leak in a Referer
    auto sp = std::make_shared<http::response<Body>>(std::move(res));
    const bool close = sp->need_eof();
    stream_.expires_after(std::chrono::seconds(60));  // a client that stops reading a big file
    http::async_write(stream_, *sp, [self = shared_from_this(), sp, close](const beast::error_code& ec, std::size_t) {
      if (ec) return self->shutdown();
      if (close) return self->shutdown();
      self->read();
    });
  }

  void shutdown() {
    beast::error_code ignored;
    stream_.socket().shutdown(tcp::socket::shutdown_send, ignored);
    stream_.close();
  }

  Core& core_;
  beast::tcp_stream stream_;
  std::shared_ptr<ListenerSlot> slot_;
  const std::string peer_;
  beast::flat_buffer buffer_;
  std::optional<http::request_parser<http::string_body>> parser_;
};

}  // namespace

void startHttpSession(Core& core, tcp::socket socket, std::shared_ptr<ListenerSlot> slot, std::string peer) {
  std::make_shared<HttpSession>(core, std::move(socket), std::move(slot), std::move(peer))->start();
}

}  // namespace polarig::protocol::detail
