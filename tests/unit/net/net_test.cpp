// The network transports of PROTOCOL.md 1.1 through real listeners on
// 127.0.0.1 port 0: TCP lines and WebSocket frames over the one method
// table, tokens and roles (-32005), the login slow-down and timeout, the
// per-listener connection bound, oversized headers and frames, and /files
// and / with their path checks, validators and previews.
#include <sys/stat.h>

#include <atomic>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <thread>

#include <gtest/gtest.h>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "polarig/protocol/server.h"
#include "polarig/protocol/tokens.h"
#include "test_clients.h"

namespace polarig::protocol {
namespace {

using namespace nettest;
namespace fs = std::filesystem;

constexpr char kOperatorToken[] = "operator-token-0123456789";
constexpr char kViewerToken[] = "viewer-token-0123456789ab";

void writeFile(const fs::path& p, const std::string& text) {
  fs::create_directories(p.parent_path());
  std::ofstream(p, std::ios::binary) << text;
}

class NetTest : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/polarig-net-XXXXXX";
    ASSERT_NE(::mkdtemp(tmpl), nullptr);
    dir_ = tmpl;
    options_.socket_path = (dir_ / "s.sock").string();
    options_.tcp = ListenAddress{"127.0.0.1", 0, "server.tcp"};
    options_.http = ListenAddress{"127.0.0.1", 0, "server.http"};
    auto tokens = Tokens::parse(std::string("# test tokens\noperator ") + kOperatorToken + "\nviewer " + kViewerToken + "\n",
                                "tokens");
    ASSERT_TRUE(tokens.ok()) << tokens.error().message;
    options_.tokens = std::make_shared<const Tokens>(std::move(tokens).value());
    options_.files_root = dir_ / "data";
    options_.console_dir = dir_ / "console";
    options_.login_delay_base = std::chrono::milliseconds(10);
    options_.login_delay_max = std::chrono::milliseconds(40);
    fs::create_directories(options_.files_root);
  }
  void TearDown() override {
    if (server_) server_->stop();
    server_.reset();
    fs::remove_all(dir_);
  }

  void startServer() {
    server_ = std::make_unique<Server>(options_);
    server_->addMethod("echo", [](Call& c) { c.reply->result(c.params); }, Access::kRead);
    server_->addMethod("whoami", [](Call& c) { c.reply->result({{"role", toString(c.role)}}); }, Access::kRead);
    for (const char* m : {"thing.change", "thing.start", "thing.remove"})
      server_->addMethod(m, [this](Call& c) {
        ++changed_;
        c.reply->result({{"changed", true}});
      }, Access::kChange);
    server_->addMethod("thing.control", [this](Call& c) {
      ++changed_;
      c.reply->result({{"controlled", true}});
    }, Access::kControl);
    server_->setLockCheck([](const json&) -> std::optional<Error> { return std::nullopt; });
    auto st = server_->listen();
    ASSERT_TRUE(st.ok()) << st.error().message;
    server_->start();
    tcp_ = portOf(server_->tcpAddress());
    http_ = portOf(server_->httpAddress());
  }

  static std::string reason(const json& response) {
    return response.value("/error/data/reason"_json_pointer, std::string());
  }
  static int code(const json& response) { return response.value("/error/code"_json_pointer, 0); }

  fs::path dir_;
  ServerOptions options_;
  std::unique_ptr<Server> server_;
  int tcp_ = 0, http_ = 0;
  std::atomic<int> changed_{0};
};

// ---- tokens file -----------------------------------------------------------

TEST(TokensTest, ParsesRolesCommentsAndRefusesBadLines) {
  auto t = Tokens::parse("operator aaaaaaaaaaaaaaaa\n\n# note\nviewer  bbbbbbbbbbbbbbbb  \r\n", "f");
  ASSERT_TRUE(t.ok());
  EXPECT_EQ(t.value().size(), 2u);
  EXPECT_EQ(t.value().check("aaaaaaaaaaaaaaaa"), Role::kOperator);
  EXPECT_EQ(t.value().check("bbbbbbbbbbbbbbbb"), Role::kViewer);
  EXPECT_EQ(t.value().check("bbbbbbbbbbbbbbb"), std::nullopt);  // a prefix
  EXPECT_EQ(t.value().check("bbbbbbbbbbbbbbbbb"), std::nullopt);  // longer
  EXPECT_EQ(t.value().check(""), std::nullopt);

  auto bad_role = Tokens::parse("admin cccccccccccccccc\n", "f");
  ASSERT_FALSE(bad_role.ok());
  EXPECT_NE(bad_role.error().message.find("f:1"), std::string::npos);
  EXPECT_NE(bad_role.error().message.find("admin"), std::string::npos);
  auto short_token = Tokens::parse("viewer secret\n", "f");
  ASSERT_FALSE(short_token.ok());
  EXPECT_EQ(short_token.error().message.find("secret"), std::string::npos) << "a token must never be quoted back";
  EXPECT_FALSE(Tokens::parse("# nothing\n", "f").ok());
}

TEST(TokensTest, FileReadableByOthersIsRefusedNamingIt) {
  char tmpl[] = "/tmp/polarig-tokens-XXXXXX";
  ASSERT_NE(::mkdtemp(tmpl), nullptr);
  const fs::path file = fs::path(tmpl) / "tokens";
  writeFile(file, std::string("operator ") + kOperatorToken + "\n");
  for (mode_t mode : {0644, 0640, 0604, 0660}) {
    ::chmod(file.c_str(), mode);
    auto t = Tokens::load(file);
    ASSERT_FALSE(t.ok()) << std::oct << mode;
    EXPECT_EQ(t.error().reason, "tokens_file_mode");
    EXPECT_NE(t.error().message.find(file.string()), std::string::npos) << t.error().message;
  }
  ::chmod(file.c_str(), 0600);
  EXPECT_TRUE(Tokens::load(file).ok());
  ::chmod(file.c_str(), 0400);
  EXPECT_TRUE(Tokens::load(file).ok());
  fs::remove_all(tmpl);
}

// ---- roles over TCP and WebSocket -----------------------------------------

TEST_F(NetTest, TcpNeedsLoginAndKnowsRoles) {
  startServer();
  TcpClient c(tcp_);
  ASSERT_TRUE(c.connected());
  for (const char* m : {"echo", "events.subscribe", "rig.connections", "no.such.method", "thing.change"}) {
    auto r = c.call(m);
    EXPECT_EQ(code(r), -32005) << m << " " << r.dump();
    EXPECT_EQ(reason(r), "login_required") << m;
  }
  EXPECT_EQ(reason(c.call("auth.login", {{"token", "operator-token-012345678X"}})), "bad_token");
  EXPECT_EQ(reason(c.call("auth.login", json::object())), "missing");
  EXPECT_EQ(reason(c.call("auth.login", {{"token", 7}})), "wrong_type");
  auto ok = c.call("auth.login", {{"token", kOperatorToken}});
  EXPECT_EQ(ok["result"]["role"], "operator") << ok.dump();
  EXPECT_EQ(c.call("whoami")["result"]["role"], "operator");
  EXPECT_EQ(c.call("thing.change")["result"]["changed"], true);
  EXPECT_EQ(code(c.call("no.such.method")), -32601);
  EXPECT_EQ(server_->loginsFailed(), 1u);
}

TEST_F(NetTest, ViewerIsRefusedEveryChangingMethodOnEveryTransport) {
  startServer();
  const auto changing = server_->operatorOnlyMethods();
  ASSERT_EQ(changing.size(), 4u);
  TcpClient tcp(tcp_);
  ASSERT_EQ(tcp.call("auth.login", {{"token", kViewerToken}})["result"]["role"], "viewer");
  WsClient ws(http_);
  ASSERT_TRUE(ws.connected());
  ASSERT_EQ(ws.call("auth.login", {{"token", kViewerToken}})["result"]["role"], "viewer");
  WsClient bearer(http_, kViewerToken);  // the same role from the upgrade's Authorization header
  ASSERT_TRUE(bearer.connected());
  for (const auto& m : changing) {
    for (json r : {tcp.call(m), ws.call(m), bearer.call(m)}) {
      EXPECT_EQ(code(r), -32005) << m << " " << r.dump();
      EXPECT_EQ(reason(r), "read_only") << m;
    }
  }
  EXPECT_EQ(changed_, 0);
  // What changes nothing stays open to viewers.
  EXPECT_EQ(ws.call("echo", {{"x", 1}})["result"]["x"], 1);
  EXPECT_EQ(bearer.call("whoami")["result"]["role"], "viewer");
  EXPECT_TRUE(ws.call("events.subscribe")["result"].contains("subscribed"));
  auto listed = tcp.call("rig.connections")["result"]["connections"];
  ASSERT_EQ(listed.size(), 3u);
  EXPECT_EQ(listed[0]["transport"], "tcp");
  EXPECT_EQ(listed[0]["role"], "viewer");
  EXPECT_EQ(listed[1]["transport"], "websocket");
}

TEST_F(NetTest, WebSocketCarriesTheSameMethodsBatchesAndEvents) {
  startServer();
  WsClient ws(http_);
  ASSERT_TRUE(ws.connected());
  ASSERT_EQ(ws.call("auth.login", {{"token", kOperatorToken}})["result"]["role"], "operator");
  EXPECT_EQ(ws.call("thing.change")["result"]["changed"], true);
  ASSERT_TRUE(ws.call("events.subscribe", {{"topics", {"shot."}}})["result"].contains("subscribed"));
  server_->publish("take.started", {{"n", 0}});
  const auto seq = server_->publish("shot.completed", {{"n", 1}});
  auto ev = ws.read();
  ASSERT_TRUE(ev.has_value());
  EXPECT_EQ((*ev)["method"], "event");
  EXPECT_EQ((*ev)["params"]["type"], "shot.completed");
  EXPECT_EQ((*ev)["params"]["seq"], seq);
  // A batch is one frame in, one frame out.
  ASSERT_TRUE(ws.sendText(R"([{"jsonrpc":"2.0","id":1,"method":"echo","params":{"a":1}},)"
                          R"({"jsonrpc":"2.0","id":2,"method":"echo","params":{"a":2}}])"));
  auto batch = ws.read();
  ASSERT_TRUE(batch && batch->is_array()) << (batch ? batch->dump() : "nothing");
  EXPECT_EQ(batch->size(), 2u);
  // auth.login is not accepted inside a batch (no pipelined guessing).
  ASSERT_TRUE(ws.sendText(R"([{"jsonrpc":"2.0","id":3,"method":"auth.login","params":{"token":"x"}}])"));
  auto refused = ws.read();
  ASSERT_TRUE(refused && refused->is_array());
  EXPECT_EQ((*refused)[0]["error"]["code"], -32600);
}

TEST_F(NetTest, SlowWebSocketViewerLosesOldestEventsAndIsTold) {
  options_.event_buffer = 16;
  startServer();
  WsClient slow(http_, kViewerToken);
  ASSERT_TRUE(slow.connected());
  ASSERT_TRUE(slow.call("events.subscribe")["result"].is_object());
  // Not read while published: the socket fills, then the bounded buffer drops.
  const std::string payload(4096, 'v');
  constexpr std::uint64_t kEvents = 3000;
  for (std::uint64_t i = 1; i <= kEvents; ++i) server_->publish("shot.completed", {{"shot", i}, {"payload", payload}});
  ASSERT_GT(server_->eventsDropped(), 0u);
  std::uint64_t received = 0, told = 0, last_seq = 0, notices = 0;
  while (last_seq < kEvents) {
    auto m = slow.read(10s);
    ASSERT_TRUE(m.has_value()) << "after seq " << last_seq;
    const json& p = (*m)["params"];
    if (p["type"] == "events.dropped") {
      ++notices;
      told += p["count"].get<std::uint64_t>();
      continue;
    }
    const auto seq = p["seq"].get<std::uint64_t>();
    EXPECT_GT(seq, last_seq);
    last_seq = seq;
    ++received;
  }
  EXPECT_GE(notices, 1u);
  EXPECT_EQ(told, server_->eventsDropped());
  EXPECT_EQ(received + told, kEvents);
}

TEST_F(NetTest, WrongBearerOnUpgradeIs401) {
  startServer();
  auto r = rawHttp(http_,
                   "GET /rpc HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                   "Authorization: Bearer not-a-valid-token-at-all\r\n\r\n");
  EXPECT_EQ(r.status, 401) << r.head;
  EXPECT_EQ(server_->loginsFailed(), 1u);
}

TEST_F(NetTest, FailedLoginsAreSlowedDownAndCloseTheConnectionAtTheLimit) {
  options_.login_delay_base = std::chrono::milliseconds(100);
  options_.login_delay_max = std::chrono::milliseconds(400);
  options_.max_login_failures = 3;
  startServer();
  TcpClient c(tcp_);
  const auto t0 = std::chrono::steady_clock::now();
  EXPECT_EQ(reason(c.call("auth.login", {{"token", "wrong-token-0123456789"}})), "bad_token");
  const auto t1 = std::chrono::steady_clock::now();
  EXPECT_EQ(reason(c.call("auth.login", {{"token", "wrong-token-0123456789"}})), "bad_token");
  const auto t2 = std::chrono::steady_clock::now();
  // Lower bounds only: a loaded machine is slower, never faster.
  EXPECT_GE(t1 - t0, std::chrono::milliseconds(100));
  EXPECT_GE(t2 - t1, std::chrono::milliseconds(200));
  // Another connection from the same address starts where this one is.
  TcpClient other(tcp_);
  const auto t3 = std::chrono::steady_clock::now();
  EXPECT_EQ(reason(other.call("auth.login", {{"token", "wrong-token-0123456789"}})), "bad_token");
  EXPECT_GE(std::chrono::steady_clock::now() - t3, std::chrono::milliseconds(400));
  // Third failure here: answered, then closed.
  EXPECT_EQ(reason(c.call("auth.login", {{"token", "wrong-token-0123456789"}})), "bad_token");
  EXPECT_TRUE(c.waitClosed());
}

TEST_F(NetTest, IdleConnectionsThatNeverLogInAreClosed) {
  options_.login_timeout = std::chrono::milliseconds(200);
  startServer();
  TcpClient tcp(tcp_);
  WsClient ws(http_);
  WsClient logged(http_, kOperatorToken);
  ASSERT_TRUE(ws.connected() && logged.connected());
  auto told = tcp.read();
  ASSERT_TRUE(told.has_value());
  EXPECT_EQ(reason(*told), "login_required");
  EXPECT_TRUE(tcp.waitClosed());
  auto ws_told = ws.read();
  ASSERT_TRUE(ws_told.has_value());
  EXPECT_EQ(reason(*ws_told), "login_required");
  EXPECT_FALSE(ws.read().has_value());
  EXPECT_EQ(ws.closeCode(), 1008);
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  EXPECT_EQ(logged.call("echo", {{"still", true}})["result"]["still"], true);
}

TEST_F(NetTest, ConnectionsAreBoundedPerListener) {
  options_.max_connections = 2;
  startServer();
  TcpClient a(tcp_), b(tcp_), c(tcp_);
  auto refused = c.read();
  ASSERT_TRUE(refused.has_value());
  EXPECT_EQ(reason(*refused), "too_many_connections");
  WsClient w1(http_), w2(http_);
  ASSERT_TRUE(w1.connected() && w2.connected());  // the HTTP listener has its own two
  auto r = httpGet(http_, "/");
  EXPECT_EQ(r.status, 503);
  EXPECT_GE(server_->connectionsRefused(), 2u);
}

TEST_F(NetTest, OversizedWebSocketMessagesAreRefused) {
  options_.max_line_bytes = 64 * 1024;
  startServer();
  WsClient ws(http_, kOperatorToken);
  ASSERT_TRUE(ws.connected());
  ASSERT_TRUE(ws.sendText(std::string(100 * 1024, ' ')));
  auto answer = ws.read();
  ASSERT_TRUE(answer.has_value());
  EXPECT_EQ(reason(*answer), "message_too_large");
  EXPECT_FALSE(ws.read().has_value());
  EXPECT_EQ(ws.closeCode(), 1009);
  // A frame announcing far more is cut at once, without reading it: a close
  // frame 1009, or (the daemon closed while our bytes were still arriving)
  // a reset that may overtake it.
  WsClient big(http_, kOperatorToken);
  ASSERT_TRUE(big.connected());
  big.sendText(std::string(1 << 20, ' '));
  auto cut = big.read();
  EXPECT_FALSE(cut.has_value()) << cut->dump();
  EXPECT_TRUE(big.closed()) << "closed, not timed out";
  EXPECT_TRUE(big.closeCode() == 1009 || big.closeCode() == 0) << big.closeCode();
  // Others are unaffected.
  WsClient fine(http_, kOperatorToken);
  EXPECT_EQ(fine.call("echo", {{"ok", 1}})["result"]["ok"], 1);
}

TEST_F(NetTest, OversizedHttpHeadersAre431) {
  startServer();
  auto r = rawHttp(http_, "GET / HTTP/1.1\r\nHost: x\r\nX-Big: " + std::string(16 * 1024, 'a') + "\r\n\r\n");
  EXPECT_EQ(r.status, 431) << r.head;
  auto ok = rawHttp(http_, "GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\nX-Small: " + std::string(1024, 'a') + "\r\n\r\n");
  EXPECT_EQ(ok.status, 404);  // no console dir here: the page saying so
  EXPECT_NE(ok.body.find("console is not installed"), std::string::npos);
  EXPECT_EQ(rawHttp(http_, "POST /files/x HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Length: 0\r\n\r\n").status, 405);
  EXPECT_EQ(httpGet(http_, "/rpc").status, 426);
}

// ---- /files and / ----------------------------------------------------------

TEST_F(NetTest, FilesNeedATokenByHeaderCookieOrQuery) {
  writeFile(options_.files_root / "emily" / "s1" / "take.json", R"({"take":1})");
  startServer();
  EXPECT_EQ(httpGet(http_, "/files/emily/s1/take.json").status, 401);
  EXPECT_EQ(httpGet(http_, "/files/emily/s1/take.json", "Authorization: Bearer wrong-token-0123456789\r\n").status, 401);
  EXPECT_EQ(httpGet(http_, "/files/emily/s1/take.json?token=wrong-token-0123456789").status, 401);
  auto bearer = httpGet(http_, "/files/emily/s1/take.json", std::string("Authorization: Bearer ") + kViewerToken + "\r\n");
  EXPECT_EQ(bearer.status, 200);
  EXPECT_EQ(bearer.body, R"({"take":1})");
  EXPECT_EQ(bearer.header("content-type"), "application/json");
  EXPECT_EQ(httpGet(http_, "/files/emily/s1/take.json", std::string("Cookie: a=b; token=") + kViewerToken + "\r\n").status,
            200);
  EXPECT_EQ(httpGet(http_, std::string("/files/emily/s1/take.json?token=") + kOperatorToken).status, 200);
}

TEST_F(NetTest, FilesRefuseTraversalDotfilesAndSymlinksOutOfTheRoot) {
  const fs::path root = options_.files_root;
  writeFile(dir_ / "secret.txt", "SECRET");
  writeFile(root / "emily" / ".hidden", "SECRET");
  writeFile(root / "emily" / ".git" / "config", "SECRET");
  writeFile(root / "emily" / "ok.txt", "fine");
  fs::create_symlink(dir_ / "secret.txt", root / "emily" / "escape.txt");
  fs::create_directory_symlink(dir_, root / "emily" / "up");
  fs::create_symlink(root / "emily" / ".hidden", root / "emily" / "to-hidden.txt");
  fs::create_symlink(root / "emily" / "ok.txt", root / "emily" / "inside.txt");
  startServer();
  const std::string auth = std::string("Authorization: Bearer ") + kOperatorToken + "\r\n";
  for (const char* target :
       {"/files/../secret.txt", "/files/emily/../../secret.txt", "/files/%2e%2e/secret.txt",
        "/files/emily/%2E%2E/%2e%2e/secret.txt", "/files/emily%2f..%2f..%2fsecret.txt", "/files//etc/passwd",
        "/files/%2fetc%2fpasswd", "/files/emily/.hidden", "/files/emily/%2ehidden", "/files/emily/.git/config",
        "/files/emily/escape.txt", "/files/emily/up/secret.txt", "/files/emily/to-hidden.txt", "/files/emily/",
        "/files/emily", "/files/emily/ok.txt%00.png", "/files/emily/%zz"}) {
    auto r = httpGet(http_, target, auth);
    EXPECT_TRUE(r.status == 404 || r.status == 400) << target << " -> " << r.status;
    EXPECT_EQ(r.body.find("SECRET"), std::string::npos) << target;
  }
  EXPECT_EQ(httpGet(http_, "/files/emily/ok.txt", auth).body, "fine");
  EXPECT_EQ(httpGet(http_, "/files/emily/inside.txt", auth).body, "fine");  // a symlink within the root is fine
}

TEST_F(NetTest, FilesHaveValidatorsAnd304) {
  writeFile(options_.files_root / "emily" / "notes.txt", "hello");
  startServer();
  const std::string auth = std::string("Authorization: Bearer ") + kViewerToken + "\r\n";
  auto first = httpGet(http_, "/files/emily/notes.txt", auth);
  ASSERT_EQ(first.status, 200);
  const std::string etag = first.header("etag");
  EXPECT_FALSE(etag.empty());
  EXPECT_FALSE(first.header("last-modified").empty());
  EXPECT_EQ(first.header("cache-control"), "no-cache");
  EXPECT_EQ(first.header("content-type"), "text/plain; charset=utf-8");
  auto again = httpGet(http_, "/files/emily/notes.txt", auth + "If-None-Match: " + etag + "\r\n");
  EXPECT_EQ(again.status, 304);
  EXPECT_TRUE(again.body.empty());
  EXPECT_EQ(httpGet(http_, "/files/emily/notes.txt", auth + "If-None-Match: \"other\"\r\n").status, 200);
  auto since = httpGet(http_, "/files/emily/notes.txt", auth + "If-Modified-Since: " + first.header("last-modified") + "\r\n");
  EXPECT_EQ(since.status, 304);
  auto head = rawHttp(http_, "HEAD /files/emily/notes.txt HTTP/1.1\r\nHost: x\r\nConnection: close\r\n" + auth + "\r\n");
  EXPECT_EQ(head.status, 200);
  EXPECT_EQ(head.header("content-length"), "5");
}

TEST_F(NetTest, SixteenBitFramesAsDownscaledPreviews) {
  // A 12-bit frame as the writer stores it: maxval 4095, big-endian samples.
  const int w = 640, h = 480;
  std::string pgm = "P5\n" + std::to_string(w) + " " + std::to_string(h) + "\n4095\n";
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      const int v = x < w / 2 ? 4095 : 0;
      pgm.push_back(static_cast<char>(v >> 8));
      pgm.push_back(static_cast<char>(v & 0xff));
    }
  writeFile(options_.files_root / "emily" / "s" / "frames" / "cam0" / "01.pgm", pgm);
  startServer();
  const std::string auth = std::string("Authorization: Bearer ") + kViewerToken + "\r\n";
  const std::string base = "/files/emily/s/frames/cam0/01.pgm";
  auto png = httpGet(http_, base + "?preview=png&size=160", auth);
  ASSERT_EQ(png.status, 200) << png.body;
  EXPECT_EQ(png.header("content-type"), "image/png");
  cv::Mat img = cv::imdecode(std::vector<uchar>(png.body.begin(), png.body.end()), cv::IMREAD_UNCHANGED);
  ASSERT_FALSE(img.empty());
  EXPECT_EQ(img.depth(), CV_8U);
  EXPECT_EQ(img.cols, 160);
  EXPECT_EQ(img.rows, 120);
  EXPECT_EQ(img.at<uchar>(60, 10), 255);  // full scale of 12 bits is white, not 1/16 grey
  EXPECT_EQ(img.at<uchar>(60, 150), 0);
  auto jpeg = httpGet(http_, base + "?preview=jpeg&size=64", auth);
  ASSERT_EQ(jpeg.status, 200);
  EXPECT_EQ(jpeg.header("content-type"), "image/jpeg");
  EXPECT_NE(jpeg.header("etag"), png.header("etag"));  // each variant its own validator
  EXPECT_EQ(httpGet(http_, base + "?preview=gif", auth).status, 400);
  EXPECT_EQ(httpGet(http_, base + "?preview=png&size=99999", auth).status, 400);
  EXPECT_EQ(httpGet(http_, base + "?preview=png&size=8", auth).status, 400);
  auto raw = httpGet(http_, base, auth);
  EXPECT_EQ(raw.status, 200);
  EXPECT_EQ(raw.body.size(), pgm.size());
  EXPECT_EQ(raw.header("content-type"), "image/x-portable-graymap");
}

TEST_F(NetTest, ConsoleStaticFilesAreServedToAnyone) {
  writeFile(options_.console_dir / "index.html", "<!doctype html><title>console</title>");
  writeFile(options_.console_dir / "js" / "app.js", "export const x = 1;");
  writeFile(options_.console_dir / ".env", "SECRET");
  startServer();
  auto index = httpGet(http_, "/");
  EXPECT_EQ(index.status, 200);
  EXPECT_EQ(index.header("content-type"), "text/html; charset=utf-8");
  EXPECT_NE(index.body.find("console"), std::string::npos);
  auto js = httpGet(http_, "/js/app.js");
  EXPECT_EQ(js.status, 200);
  EXPECT_EQ(js.header("content-type"), "text/javascript; charset=utf-8");
  EXPECT_EQ(httpGet(http_, "/.env").status, 404);
  EXPECT_EQ(httpGet(http_, "/../s.sock").status, 404);
  EXPECT_EQ(httpGet(http_, "/nothing.html").status, 404);
}

TEST_F(NetTest, KeepAliveServesSeveralRequestsOnOneConnection) {
  writeFile(options_.console_dir / "index.html", "x");
  startServer();
  auto r = rawHttp(http_, "GET / HTTP/1.1\r\nHost: x\r\n\r\nGET /index.html HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
  EXPECT_EQ(r.status, 200);
  EXPECT_NE(r.body.find("HTTP/1.1 200"), std::string::npos) << "the second answer follows on the same connection";
}

TEST_F(NetTest, BadListenAddressNamesTheField) {
  options_.http = ListenAddress{"not-an-ip", 7611, "server.http"};
  Server s(options_);
  auto st = s.listen();
  ASSERT_FALSE(st.ok());
  EXPECT_NE(st.error().message.find("server.http"), std::string::npos) << st.error().message;
}

// The tokens file is re-read when it changes (mtime, size or inode), checked
// at each login; a changed file that is refused keeps the tokens before.
TEST_F(NetTest, ChangedTokensFileIsReReadAtTheNextLogin) {
  const fs::path file = dir_ / "tokens";
  auto write = [&](const std::string& text, mode_t mode) {
    const fs::path tmp = dir_ / "tokens.new";
    {
      std::ofstream(tmp) << text;
    }
    ASSERT_EQ(::chmod(tmp.c_str(), mode), 0);
    fs::rename(tmp, file);  // a new inode: seen even within one mtime tick
  };
  const std::string second = "operator-second-token-0123456789";
  write(std::string("operator ") + kOperatorToken + "\n", 0600);
  auto loaded = Tokens::load(file);
  ASSERT_TRUE(loaded.ok()) << loaded.error().message;
  options_.tokens = std::make_shared<const Tokens>(std::move(loaded).value());
  options_.tokens_file = file;
  startServer();

  TcpClient before(tcp_);
  EXPECT_EQ(before.call("auth.login", {{"token", kOperatorToken}})["result"]["role"], "operator");
  EXPECT_EQ(reason(before.call("auth.login", {{"token", second}})), "bad_token");
  EXPECT_EQ(server_->tokensReloaded(), 0u);

  write("viewer " + second + "\n", 0600);  // the first token is withdrawn
  TcpClient after(tcp_);
  EXPECT_EQ(after.call("auth.login", {{"token", second}})["result"]["role"], "viewer");
  EXPECT_EQ(reason(after.call("auth.login", {{"token", kOperatorToken}})), "bad_token");
  EXPECT_EQ(server_->tokensReloaded(), 1u);
  // A connection logged in before keeps its role, though its token is withdrawn.
  EXPECT_EQ(before.call("whoami")["result"]["role"], "operator");

  // Readable by others: refused, the tokens before stay (and it is not re-read again).
  write(std::string("operator ") + kOperatorToken + "\n", 0644);
  TcpClient refused(tcp_);
  EXPECT_EQ(refused.call("auth.login", {{"token", second}})["result"]["role"], "viewer");
  EXPECT_EQ(reason(refused.call("auth.login", {{"token", kOperatorToken}})), "bad_token");
  EXPECT_EQ(server_->tokensReloaded(), 1u);
  // Made 0600 (a chmod changes no mtime, size or inode: rewritten instead).
  write(std::string("operator ") + kOperatorToken + "\n", 0600);
  TcpClient fixed(tcp_);
  EXPECT_EQ(fixed.call("auth.login", {{"token", kOperatorToken}})["result"]["role"], "operator");
  EXPECT_EQ(server_->tokensReloaded(), 2u);
}

}  // namespace
}  // namespace polarig::protocol
