// Line-delimited JSON-RPC over a stream socket: the Unix socket and TCP are
// the same bytes (PROTOCOL.md "Framing"); only TCP starts logged out.
#include <sys/socket.h>

#include <algorithm>

#include <spdlog/spdlog.h>

#include "core.h"
#include "jsonrpc.h"

namespace polarig::protocol::detail {
namespace {

constexpr std::size_t kReadChunk = 64 * 1024;

template <typename Socket>
class StreamConnection final : public Connection {
 public:
  StreamConnection(Core& core, std::uint64_t id, Socket socket, std::shared_ptr<ListenerSlot> slot, Role role,
                   std::string peer, const char* name)
      : Connection(core, id, std::move(slot), role, std::move(peer)), socket_(std::move(socket)), chunk_(kReadChunk),
        name_(name) {}

 protected:
  void startTransport() override { readMore(); }
  void pumpInput() override { processLines(); }
  const char* transportName() const override { return name_; }

  void writeMessages(const std::vector<std::string_view>& messages) override {
    buffers_.clear();
    for (auto m : messages) buffers_.push_back(asio::buffer(m.data(), m.size()));
    asio::async_write(socket_, buffers_,
                      [self = std::static_pointer_cast<StreamConnection>(shared_from_this())](
                          const error_code& ec, std::size_t) { self->onWritten(ec); });
  }

  void closeTransport() override {
    error_code ignored;
    socket_.shutdown(asio::socket_base::shutdown_both, ignored);
    socket_.close(ignored);
  }

 private:
  void readMore() {
    if (inputBlocked() || reading_) return;
    // Never hold more than one line's limit plus its '\n': a line that has
    // not ended by then is refused without reading the rest of it.
    const std::size_t limit = maxMessageBytes() + 1;
    const std::size_t room = limit > in_.size() ? limit - in_.size() : 0;
    if (room == 0) return;  // processLines() has already refused the line
    reading_ = true;
    socket_.async_read_some(asio::buffer(chunk_.data(), std::min(room, chunk_.size())),
                            [self = std::static_pointer_cast<StreamConnection>(shared_from_this())](
                                const error_code& ec, std::size_t n) { self->onRead(ec, n); });
  }

  void onRead(const error_code& ec, std::size_t n) {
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

  void processLines() {
    std::size_t start = 0;
    bool found_all = true;  // stopped because no '\n' is left (not paused/closed)
    while (!closed_ && !closing_) {
      if (inputBlocked()) {
        found_all = false;
        break;
      }
      const std::size_t nl = in_.find('\n', std::max(start, scan_from_));
      if (nl == std::string::npos) break;
      const std::string_view line(in_.data() + start, nl - start);
      start = nl + 1;
      scan_from_ = 0;
      if (line.size() > maxMessageBytes()) {
        // Unreachable while reads stop at the limit; kept so the rule holds alone.
        in_.clear();
        refuseTooLarge();
        return;
      }
      handleMessage(line);
    }
    if (closed_) return;
    in_.erase(0, start);
    // A 1 MiB line once must not pin 1 MiB per idle connection for ever.
    if (in_.empty() && in_.capacity() > 4 * kReadChunk) in_.shrink_to_fit();
    scan_from_ = found_all ? in_.size() : 0;
    if (!closing_ && in_.size() > maxMessageBytes() && in_.find('\n') == std::string::npos) {
      in_.clear();
      in_.shrink_to_fit();
      refuseTooLarge();
      return;
    }
    readMore();
  }

  Socket socket_;
  std::vector<char> chunk_;
  const char* name_;
  std::string in_;             // bytes read and not yet consumed: at most one partial line
  std::size_t scan_from_ = 0;  // in_[0, scan_from_) is known to hold no '\n'
  bool reading_ = false;
  std::vector<asio::const_buffer> buffers_;
};

}  // namespace

std::shared_ptr<Connection> makeUnixConnection(Core& core, asio::local::stream_protocol::socket socket,
                                               std::shared_ptr<ListenerSlot> slot) {
  // The socket's file mode is its access control: no login needed.
  return std::make_shared<StreamConnection<asio::local::stream_protocol::socket>>(
      core, core.nextConnectionId(), std::move(socket), std::move(slot), Role::kOperator, std::string(), "unix");
}

std::shared_ptr<Connection> makeTcpConnection(Core& core, asio::ip::tcp::socket socket,
                                              std::shared_ptr<ListenerSlot> slot, std::string peer) {
  return std::make_shared<StreamConnection<asio::ip::tcp::socket>>(
      core, core.nextConnectionId(), std::move(socket), std::move(slot), Role::kNone, std::move(peer), "tcp");
}

void refuseStream(int fd, std::size_t max_connections, bool http) {
  std::string text;
  const std::string message = "Too many clients are connected (" + std::to_string(max_connections) +
                              "); close one and try again.";
  if (http) {
    const std::string body = message + "\n";
    text = "HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain; charset=utf-8\r\nRetry-After: 5\r\n"
           "Connection: close\r\nContent-Length: " +
           std::to_string(body.size()) + "\r\n\r\n" + body;
  } else {
    text = toLine(errorResponse(nullptr, rpcError(kNotAllowed, "too_many_connections", message)));
  }
  // Best effort and never blocking: it fits any socket buffer.
  [[maybe_unused]] const auto sent = ::send(fd, text.data(), text.size(), MSG_NOSIGNAL | MSG_DONTWAIT);
  ::shutdown(fd, SHUT_RDWR);
}

}  // namespace polarig::protocol::detail
