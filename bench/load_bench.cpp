// The sequencer benchmark's take (polarized-gradient-15 on the embedded
// simulated rig: 5 ms exposure, 10 ms readout, 1 ms light settle, 20 ms
// polarizer switch) run through a real polarigd over its Unix socket, first
// with no other client, then with 64 clients attached in the same run:
//   - 32 connections polling rig.status in a loop (each sends the next
//     request as soon as its answer arrives: 32 requests always waiting),
//   - 16 connections subscribed to every event and reading them,
//   - 16 connections subscribed to every event and never reading.
// With --ws-viewers N a phase in between attaches N WebSocket viewers
// (polarigd --http on 127.0.0.1, viewer tokens), each subscribed to every
// event and, like the console, fetching a 256-pixel JPEG preview of every
// frame of each shot.completed over HTTP /files. With --paced-hz H a last
// phase runs the same 64 clients with each poller sending rig.status H times
// a second (what a monitor does) instead of back to back: 32 back-to-back
// pollers measure the daemon's throughput, whose queueing alone (Little's
// law: 32 / answers per second) sets their latency; paced pollers measure
// how long one answer takes while a take runs.
// Reports, per phase, the take's actual/planned time (from take.json timing),
// the largest shot slip (a shot's trigger offset from take start minus the
// plan's, from take.json), rig.status latency under load, and the daemon's
// RSS before and after.
//
//   build/release/bin/load_bench [--takes N] [--ws-viewers N [--viewer-previews false]] [--paced-hz HZ] [--daemon PATH] [--config RIG.json] [--dir DIR]
//
// Loopback only: a Unix socket (and with --ws-viewers a 127.0.0.1 HTTP port)
// in a temporary directory.
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "bench_util.h"
#include "polarig/cli/client.h"

namespace fs = std::filesystem;
using nlohmann::json;
using Clock = std::chrono::steady_clock;

namespace {

double secondsSince(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}

int connectUnix(const fs::path& path) {
  const int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return -1;
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  std::strncpy(addr.sun_path, path.c_str(), sizeof addr.sun_path - 1);
  if (::connect(fd, reinterpret_cast<const sockaddr*>(&addr), sizeof addr) != 0) {
    ::close(fd);
    return -1;
  }
  return fd;
}

bool sendAll(int fd, const std::string& s) {
  std::size_t off = 0;
  while (off < s.size()) {
    const ssize_t n = ::send(fd, s.data() + off, s.size() - off, MSG_NOSIGNAL);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) return false;
    off += static_cast<std::size_t>(n);
  }
  return true;
}

std::string request(int id, const std::string& method, const json& params = json::object()) {
  return json{{"jsonrpc", "2.0"}, {"id", id}, {"method", method}, {"params", params}}.dump() + "\n";
}

// A blocking client for the benchmark's own calls; skips events.
class Control {
 public:
  explicit Control(int fd) : fd_(fd) {}
  ~Control() {
    if (fd_ >= 0) ::close(fd_);
  }
  // The answer's result, or nullopt (printing why) on an error or time-out.
  std::optional<json> call(const std::string& method, const json& params, double timeout_s) {
    const int id = next_id_++;
    if (!sendAll(fd_, request(id, method, params))) {
      std::fprintf(stderr, "%s: send failed\n", method.c_str());
      return std::nullopt;
    }
    const auto deadline = Clock::now() + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(timeout_s));
    for (;;) {
      const std::size_t nl = in_.find('\n');
      if (nl != std::string::npos) {
        const json msg = json::parse(in_.substr(0, nl), nullptr, false);
        in_.erase(0, nl + 1);
        if (!msg.is_object() || !msg.contains("id") || msg["id"] != id) continue;
        if (msg.contains("error")) {
          std::fprintf(stderr, "%s: %s\n", method.c_str(), msg["error"].dump().c_str());
          return std::nullopt;
        }
        return msg["result"];
      }
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now()).count();
      if (left <= 0) {
        std::fprintf(stderr, "%s: no answer in %.0f s\n", method.c_str(), timeout_s);
        return std::nullopt;
      }
      pollfd p{fd_, POLLIN, 0};
      if (::poll(&p, 1, static_cast<int>(left)) <= 0) continue;
      char buf[65536];
      const ssize_t n = ::recv(fd_, buf, sizeof buf, 0);
      if (n <= 0) {
        std::fprintf(stderr, "%s: connection closed\n", method.c_str());
        return std::nullopt;
      }
      in_.append(buf, static_cast<std::size_t>(n));
    }
  }

 private:
  int fd_;
  int next_id_ = 1;
  std::string in_;
};

// The 64 clients. Pollers and readers each run on one thread that serves
// all their connections with poll(), so the load on the daemon is 32
// outstanding rig.status requests at all times without 64 client threads
// competing with the daemon for the two cores' scheduler.
class Load {
 public:
  // poll_interval zero: each poller sends its next rig.status as soon as the
  // last is answered (the load); otherwise once per interval.
  Load(const fs::path& socket, int pollers, int readers, int deaf,
       Clock::duration poll_interval = Clock::duration::zero())
      : interval_(poll_interval) {
    for (int i = 0; i < pollers; ++i) poll_fds_.push_back(connectUnix(socket));
    for (int i = 0; i < readers + deaf; ++i) {
      const int fd = connectUnix(socket);
      (i < readers ? read_fds_ : deaf_fds_).push_back(fd);
      // Subscribed to every event; the answer is read with the events (or never).
      if (fd >= 0) sendAll(fd, request(1, "events.subscribe", json{{"topics", json::array({""})}}));
    }
    for (int fd : poll_fds_) ok_ = ok_ && fd >= 0;
    for (int fd : read_fds_) ok_ = ok_ && fd >= 0;
    for (int fd : deaf_fds_) ok_ = ok_ && fd >= 0;
  }
  ~Load() {
    stop();
    for (auto* v : {&poll_fds_, &read_fds_, &deaf_fds_})
      for (int fd : *v)
        if (fd >= 0) ::close(fd);
  }
  bool ok() const { return ok_; }

  void start(double max_seconds) {
    const auto until = Clock::now() + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(max_seconds));
    poll_thread_ = std::thread([this, until] { runPollers(until); });
    read_thread_ = std::thread([this, until] { runReaders(until); });
  }
  void stop() {
    stop_ = true;
    if (poll_thread_.joinable()) poll_thread_.join();
    if (read_thread_.joinable()) read_thread_.join();
  }
  // Only samples taken while `recording` is set count.
  void record(bool on) { recording_ = on; }
  const std::vector<double>& latenciesUs() const { return latencies_us_; }
  std::uint64_t statusErrors() const { return status_errors_; }
  std::uint64_t eventsRead() const { return events_read_; }
  std::uint64_t droppedNotices() const { return dropped_notices_; }

 private:
  void runPollers(Clock::time_point until) {
    const std::string line = request(7, "rig.status");
    const std::size_t n = poll_fds_.size();
    std::vector<std::string> in(n);
    std::vector<Clock::time_point> sent(n), due(n);
    std::vector<bool> waiting(n, true);  // a request is out on this connection
    std::vector<pollfd> pfds;
    const auto begin = Clock::now();
    for (std::size_t i = 0; i < n; ++i) {
      pfds.push_back({poll_fds_[i], POLLIN, 0});
      if (interval_.count() > 0) {
        // Monitors are not synchronised: spread their phases over the interval
        // (in step, the last of 32 would wait for the 31 before it every time).
        waiting[i] = false;
        due[i] = begin + interval_ * static_cast<long>(i) / static_cast<long>(n);
        continue;
      }
      sent[i] = Clock::now();
      sendAll(poll_fds_[i], line);
    }
    char buf[65536];
    while (!stop_ && Clock::now() < until) {
      // Paced pollers: send each one whose time has come, and sleep no
      // longer than until the next one is due.
      auto wake = Clock::now() + std::chrono::milliseconds(100);
      if (interval_.count() > 0) {
        const auto now = Clock::now();
        for (std::size_t i = 0; i < n; ++i) {
          if (waiting[i] || pfds[i].fd < 0) continue;
          if (due[i] <= now) {
            sent[i] = now;
            waiting[i] = true;
            sendAll(pfds[i].fd, line);
          } else {
            wake = std::min(wake, due[i]);
          }
        }
      }
      const auto left = std::max<Clock::duration>(wake - Clock::now(), Clock::duration::zero());
      const timespec ts{static_cast<time_t>(std::chrono::duration_cast<std::chrono::seconds>(left).count()),
                        static_cast<long>((left % std::chrono::seconds(1)).count())};
      if (::ppoll(pfds.data(), pfds.size(), &ts, nullptr) <= 0) continue;
      for (std::size_t i = 0; i < n; ++i) {
        if (!(pfds[i].revents & POLLIN)) continue;
        const ssize_t got = ::recv(pfds[i].fd, buf, sizeof buf, MSG_DONTWAIT);
        if (got <= 0) {
          pfds[i].fd = -1;  // closed: stop polling it (counted as an error)
          ++status_errors_;
          continue;
        }
        in[i].append(buf, static_cast<std::size_t>(got));
        std::size_t nl;
        while ((nl = in[i].find('\n')) != std::string::npos) {
          const auto now = Clock::now();
          const bool good = in[i].find("\"result\"") < nl;
          in[i].erase(0, nl + 1);
          if (!good) ++status_errors_;
          if (recording_ && latencies_us_.size() < kMaxSamples)
            latencies_us_.push_back(std::chrono::duration<double, std::micro>(now - sent[i]).count());
          if (interval_.count() > 0) {
            waiting[i] = false;
            due[i] = sent[i] + interval_;
          } else {
            sent[i] = now;
            sendAll(pfds[i].fd, line);
          }
        }
      }
    }
  }

  void runReaders(Clock::time_point until) {
    std::vector<pollfd> pfds;
    for (int fd : read_fds_) pfds.push_back({fd, POLLIN, 0});
    std::vector<std::string> in(pfds.size());
    char buf[65536];
    while (!stop_ && Clock::now() < until) {
      if (::poll(pfds.data(), pfds.size(), 100) <= 0) continue;
      for (std::size_t i = 0; i < pfds.size(); ++i) {
        if (!(pfds[i].revents & POLLIN)) continue;
        const ssize_t n = ::recv(pfds[i].fd, buf, sizeof buf, MSG_DONTWAIT);
        if (n <= 0) {
          pfds[i].fd = -1;
          continue;
        }
        in[i].append(buf, static_cast<std::size_t>(n));
        std::size_t nl;
        while ((nl = in[i].find('\n')) != std::string::npos) {
          if (in[i].find("\"events.dropped\"") < nl) ++dropped_notices_;
          else if (in[i].find("\"method\":\"event\"") < nl) ++events_read_;
          in[i].erase(0, nl + 1);
        }
      }
    }
  }

  const Clock::duration interval_;
  std::vector<int> poll_fds_, read_fds_, deaf_fds_;
  bool ok_ = true;
  std::atomic<bool> stop_{false};
  std::atomic<bool> recording_{false};
  std::thread poll_thread_, read_thread_;
  static constexpr std::size_t kMaxSamples = 20'000'000;  // bounded: 160 MB at most
  std::vector<double> latencies_us_;  // poller thread only until stop()
  std::atomic<std::uint64_t> status_errors_{0};
  std::atomic<std::uint64_t> events_read_{0};
  std::atomic<std::uint64_t> dropped_notices_{0};
};

// GET on a fresh 127.0.0.1 connection; the status code (0: no answer).
int httpGetStatus(int port, const std::string& target, std::size_t& body_bytes) {
  const int fd = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_port = htons(static_cast<uint16_t>(port));
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  if (::connect(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0) {
    ::close(fd);
    return 0;
  }
  sendAll(fd, "GET " + target + " HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n");
  std::string in;
  char buf[65536];
  const auto deadline = Clock::now() + std::chrono::seconds(10);
  while (Clock::now() < deadline) {
    pollfd p{fd, POLLIN, 0};
    if (::poll(&p, 1, 100) <= 0) continue;
    const ssize_t n = ::recv(fd, buf, sizeof buf, 0);
    if (n <= 0) break;
    in.append(buf, static_cast<std::size_t>(n));
  }
  ::close(fd);
  const auto head_end = in.find("\r\n\r\n");
  body_bytes = head_end == std::string::npos ? 0 : in.size() - head_end - 4;
  return in.size() > 12 ? std::atoi(in.substr(9, 3).c_str()) : 0;
}

// N WebSocket viewers, one thread each (as N browsers would be): logged in
// as viewer, subscribed to every event, fetching a preview of every frame
// that shot.completed names.
class Viewers {
 public:
  Viewers(int n, int http_port, std::string token, fs::path storage_root, bool previews)
      : port_(http_port), token_(std::move(token)), root_(std::move(storage_root)), previews_on_(previews) {
    for (int i = 0; i < n; ++i) {
      auto c = std::make_unique<polarig::cli::Client>();
      polarig::cli::Endpoint e;
      e.kind = polarig::cli::Endpoint::Kind::kWebSocket;
      e.host = "127.0.0.1";
      e.port = http_port;
      e.path = "/rpc";
      using Ms = std::chrono::milliseconds;
      ok_ = ok_ && c->connect(e, Ms(5000)).ok() && c->login(token_, Ms(5000)).ok() &&
            c->call("events.subscribe", json::object(), Ms(5000)).ok();
      clients_.push_back(std::move(c));
    }
  }
  ~Viewers() { stop(); }
  bool ok() const { return ok_; }
  void start() {
    for (auto& c : clients_) threads_.emplace_back([this, client = c.get()] { run(*client); });
  }
  void stop() {
    stop_ = true;
    for (auto& t : threads_) t.join();
    threads_.clear();
  }
  std::uint64_t events() const { return events_; }
  std::uint64_t previews() const { return previews_; }
  std::uint64_t previewErrors() const { return preview_errors_; }
  std::vector<double> previewMs() {
    std::lock_guard lock(mutex_);
    return preview_ms_;
  }

 private:
  void run(polarig::cli::Client& c) {
    while (!stop_) {
      auto e = c.nextEvent(std::chrono::milliseconds(100));
      if (e.status == polarig::cli::ClientStatus::kTimeout) continue;
      if (!e.ok()) {
        ++preview_errors_;
        return;
      }
      ++events_;
      if (!previews_on_ || e.params.value("type", "") != "shot.completed") continue;
      for (const json& f : e.params.value("frames", json::array())) {
        const fs::path rel = fs::path(f.value("file", "")).lexically_relative(root_);
        const auto t = Clock::now();
        std::size_t bytes = 0;
        const int status = httpGetStatus(port_, "/files/" + rel.string() + "?preview=jpeg&size=256&token=" + token_, bytes);
        const double ms = std::chrono::duration<double, std::milli>(Clock::now() - t).count();
        if (status != 200 || bytes == 0) {
          ++preview_errors_;
          continue;
        }
        ++previews_;
        std::lock_guard lock(mutex_);
        if (preview_ms_.size() < 1'000'000) preview_ms_.push_back(ms);
      }
    }
  }

  int port_;
  std::string token_;
  fs::path root_;
  bool previews_on_;
  bool ok_ = true;
  std::vector<std::unique_ptr<polarig::cli::Client>> clients_;
  std::vector<std::thread> threads_;
  std::atomic<bool> stop_{false};
  std::atomic<std::uint64_t> events_{0}, previews_{0}, preview_errors_{0};
  std::mutex mutex_;
  std::vector<double> preview_ms_;
};

// One take's figures from its take.json.
struct TakeFigures {
  std::string status;
  double ratio = 0;          // actual / planned duration
  double max_slip_ms = 0;    // largest (actual - planned) trigger offset of a stored shot
  int shots_retaken = 0;
};

TakeFigures readTake(const fs::path& dir) {
  TakeFigures f;
  std::ifstream in(dir / "take.json");
  const json m = json::parse(in, nullptr, false);
  if (m.is_discarded()) return f;
  f.status = m.value("status", "");
  const json timing = m.value("timing", json::object());
  f.ratio = timing.value("actual_over_planned", 0.0);
  f.shots_retaken = timing.value("shots_retaken", 0);
  // The plan's trigger offsets by protocol index: a re-shot shot is measured
  // against where the plan put it, not against its re-timed deadline.
  std::map<int, double> planned;
  for (const json& s : m["plan"].value("shots", json::array()))
    planned[s.value("index", -1)] = s.value("trigger_ms", 0.0);
  for (const json& s : m.value("shots", json::array())) {
    if (s.value("superseded", false)) continue;
    const auto it = planned.find(s.value("index", -1));
    if (it == planned.end()) continue;
    f.max_slip_ms = std::max(f.max_slip_ms, s.value("actual_ms", 0.0) - it->second);
  }
  return f;
}

long rssKiB(pid_t pid, const char* key = "VmRSS:") {
  std::ifstream in("/proc/" + std::to_string(pid) + "/status");
  std::string line;
  while (std::getline(in, line))
    if (line.rfind(key, 0) == 0) return std::stol(line.substr(std::strlen(key)));
  return -1;
}

struct Phase {
  std::vector<double> ratios, slips_ms;
  int failed = 0, retaken = 0;
};

// Runs `takes` takes one after the other; false when one could not run at all.
bool runTakes(Control& ctl, int takes, const char* label, Phase& out) {
  for (int i = 0; i < takes; ++i) {
    auto started = ctl.call("capture.start", {{"expression", std::string(label) + std::to_string(i)}}, 30);
    if (!started) return false;
    auto ended = ctl.call("capture.wait", {{"take_id", (*started)["take_id"]}, {"timeout_s", 60}}, 70);
    if (!ended) return false;
    const TakeFigures f = readTake((*started)["path"].get<std::string>());
    if (f.status != "complete") {
      ++out.failed;
      std::fprintf(stderr, "take %s: %s\n", (*started)["take_id"].get<std::string>().c_str(), f.status.c_str());
      continue;
    }
    out.ratios.push_back(f.ratio);
    out.slips_ms.push_back(f.max_slip_ms);
    out.retaken += f.shots_retaken;
  }
  return true;
}

void printPhase(const char* name, const Phase& p) {
  std::printf("%-10s takes complete %zu, failed %d, shots re-shot %d\n", name, p.ratios.size(), p.failed,
              p.retaken);
  std::printf("%-10s actual / planned: median %.4f, max %.4f; largest shot slip: median %.2f ms, max %.2f ms\n",
              name, polarig::bench::median(p.ratios), polarig::bench::percentile(p.ratios, 100),
              polarig::bench::median(p.slips_ms), polarig::bench::percentile(p.slips_ms, 100));
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"polarigd under client load"};
  int takes = 10;
  std::string daemon = (fs::canonical("/proc/self/exe").parent_path() / "polarigd").string();
  std::string dir = (fs::temp_directory_path() / ("polarig-loadbench-" + std::to_string(getpid()))).string();
  int ws_viewers = 0;
  app.add_option("--takes", takes, "takes per phase (no clients, [WebSocket viewers,] then 64 clients)");
  app.add_option("--ws-viewers", ws_viewers,
                 "a phase with N WebSocket viewers (polarigd --http), each reading every event and "
                 "fetching every frame's preview")
      ->check(CLI::Range(0, 256));
  bool fetch_previews = true;
  app.add_option("--viewer-previews", fetch_previews,
                 "whether the viewers fetch every frame's preview (true) or only read events (false)");
  app.add_option("--daemon", daemon, "the polarigd to measure");
  double paced_hz = 0;
  app.add_option("--paced-hz", paced_hz,
                 "also a phase with the 32 pollers each sending rig.status at this rate (a monitor's load; "
                 "0: no such phase)")
      ->check(CLI::Range(0.0, 1000.0));
  std::string config;
  app.add_option("--config", config, "the rig config polarigd runs (default: its embedded simulated rig)");
  app.add_option("--dir", dir, "socket and storage (same disk as a real session)");
  CLI11_PARSE(app, argc, argv);
  std::setvbuf(stdout, nullptr, _IOLBF, 0);
  ::signal(SIGPIPE, SIG_IGN);

  std::string load_at_start;  // how busy the machine was: the figures depend on it
  {
    std::ifstream in("/proc/loadavg");
    std::getline(in, load_at_start);
    load_at_start = load_at_start.substr(0, load_at_start.find(' ', load_at_start.find(' ') + 1));
  }
  fs::create_directories(dir);
  const fs::path socket = fs::path(dir) / "polarigd.sock";
  const fs::path log = fs::path(dir) / "polarigd.log";
  const fs::path tokens = fs::path(dir) / "tokens";
  const std::string viewer_token = "loadbench-viewer-" + std::to_string(getpid()) + "-0123456789";
  if (ws_viewers > 0) {
    std::ofstream(tokens) << "viewer " << viewer_token << "\n";
    fs::permissions(tokens, fs::perms::owner_read | fs::perms::owner_write, fs::perm_options::replace);
  }
  std::vector<std::string> args = {daemon, "--socket", socket.string(), "--storage", (fs::path(dir) / "data").string(),
                                   "--log-level", "warn"};
  if (!config.empty()) args.insert(args.end(), {"--config", config});
  if (ws_viewers > 0) args.insert(args.end(), {"--http", "127.0.0.1:0", "--tokens", tokens.string()});
  std::vector<char*> argv_daemon;
  for (auto& a : args) argv_daemon.push_back(a.data());
  argv_daemon.push_back(nullptr);
  const pid_t pid = ::fork();
  if (pid == 0) {
    const int fd = ::open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    if (fd >= 0) ::dup2(fd, 2), ::dup2(fd, 1);
    ::execv(daemon.c_str(), argv_daemon.data());
    _exit(127);
  }
  int fd = -1;
  for (int i = 0; i < 400 && fd < 0; ++i) {
    fd = connectUnix(socket);
    if (fd < 0) std::this_thread::sleep_for(std::chrono::milliseconds(25));
  }
  int rc = 1;
  [&] {
    if (fd < 0) {
      std::fprintf(stderr, "polarigd (%s) did not open its socket; see %s\n", daemon.c_str(), log.c_str());
      return;
    }
    Control ctl(fd);
    if (!ctl.call("session.open", {{"subject", "loadbench"}}, 10)) return;
    Phase warm;
    if (!runTakes(ctl, 1, "warmup", warm)) return;

    // rig.status with nobody else connected, between takes.
    std::vector<double> idle_us;
    for (int i = 0; i < 2000; ++i) {
      const auto t = Clock::now();
      if (!ctl.call("rig.status", json::object(), 5)) return;
      idle_us.push_back(std::chrono::duration<double, std::micro>(Clock::now() - t).count());
    }
    const long rss_before = rssKiB(pid);

    Phase quiet, loaded, viewed;
    if (!runTakes(ctl, takes, "quiet", quiet)) return;
    const long rss_quiet = rssKiB(pid);

    std::uint64_t viewer_events = 0, viewer_previews = 0, viewer_errors = 0;
    std::vector<double> preview_ms;
    if (ws_viewers > 0) {
      auto info = ctl.call("rig.info", json::object(), 5);
      if (!info) return;
      const std::string http = (*info)["listeners"].value("http", std::string());
      if (http.empty()) {
        std::fprintf(stderr, "polarigd has no HTTP listener (rig.info.listeners)\n");
        return;
      }
      Viewers viewers(ws_viewers, std::stoi(http.substr(http.rfind(':') + 1)), viewer_token,
                      (*info).value("storage_root", std::string()), fetch_previews);
      if (!viewers.ok()) {
        std::fprintf(stderr, "could not connect the %d WebSocket viewers\n", ws_viewers);
        return;
      }
      viewers.start();
      const bool viewed_ok = runTakes(ctl, takes, "viewed", viewed);
      std::this_thread::sleep_for(std::chrono::milliseconds(500));  // the last previews
      viewers.stop();
      if (!viewed_ok) return;
      viewer_events = viewers.events();
      viewer_previews = viewers.previews();
      viewer_errors = viewers.previewErrors();
      preview_ms = viewers.previewMs();
    }

    Load load(socket, 32, 16, 16);
    if (!load.ok()) {
      std::fprintf(stderr, "could not connect the 64 clients\n");
      return;
    }
    const auto load_start = Clock::now();
    load.start(600);  // bounded: the take phase ends long before
    std::this_thread::sleep_for(std::chrono::milliseconds(500));
    load.record(true);
    const bool loaded_ok = runTakes(ctl, takes, "loaded", loaded);
    load.record(false);
    const double load_s = secondsSince(load_start);
    const long rss_loaded = rssKiB(pid);
    load.stop();
    if (!loaded_ok) return;

    Phase paced;
    std::vector<double> paced_lat;
    std::uint64_t paced_errors = 0;
    double paced_s = 0;
    if (paced_hz > 0) {
      Load monitors(socket, 32, 16, 16,
                    std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / paced_hz)));
      if (!monitors.ok()) {
        std::fprintf(stderr, "could not connect the 64 paced clients\n");
        return;
      }
      const auto paced_start = Clock::now();
      monitors.start(600);
      std::this_thread::sleep_for(std::chrono::milliseconds(500));
      monitors.record(true);
      const bool paced_ok = runTakes(ctl, takes, "paced", paced);
      monitors.record(false);
      paced_s = secondsSince(paced_start);
      monitors.stop();
      if (!paced_ok) return;
      paced_lat = monitors.latenciesUs();
      paced_errors = monitors.statusErrors();
    }
    auto status = ctl.call("rig.status", json::object(), 5);

    const auto& lat = load.latenciesUs();
    std::printf("load benchmark: polarigd %s, %s, polarized-gradient-15\n", daemon.c_str(),
                config.empty() ? "embedded sim rig (2 sim cameras 1024x768)" : ("rig " + config).c_str());
    std::printf("machine: %s; load average at start %s\n", polarig::bench::machineLine().c_str(),
                load_at_start.c_str());
    std::printf("takes per phase: %d; load: 32 connections polling rig.status back to back, "
                "16 subscribed and reading, 16 subscribed and never reading\n", takes);
    printPhase("no load", quiet);
    const double q = polarig::bench::median(quiet.ratios), l = polarig::bench::median(loaded.ratios);
    if (ws_viewers > 0) {
      char name[32];
      std::snprintf(name, sizeof name, "%d viewers", ws_viewers);
      printPhase(name, viewed);
      const double v = polarig::bench::median(viewed.ratios);
      std::printf("%s median actual/planned minus no load: %+.4f (issue 12: within 0.02)\n", name, v - q);
      std::printf("%s: %llu events read, %llu previews fetched (%llu errors), preview p50 %.1f ms, p99 %.1f ms, "
                  "max %.1f ms\n",
                  name, static_cast<unsigned long long>(viewer_events), static_cast<unsigned long long>(viewer_previews),
                  static_cast<unsigned long long>(viewer_errors), polarig::bench::percentile(preview_ms, 50),
                  polarig::bench::percentile(preview_ms, 99), polarig::bench::percentile(preview_ms, 100));
    }
    printPhase("64 clients", loaded);
    std::printf("median ratio loaded / quiet: %.4f\n", q > 0 ? l / q : 0.0);
    std::printf("rig.status idle (1 client, 2000 calls): p50 %.3f ms, p99 %.3f ms, max %.3f ms\n",
                polarig::bench::percentile(idle_us, 50) / 1e3, polarig::bench::percentile(idle_us, 99) / 1e3,
                polarig::bench::percentile(idle_us, 100) / 1e3);
    std::printf("rig.status under load (%zu calls, %.0f/s, %llu errors): p50 %.3f ms, p99 %.3f ms, max %.3f ms\n",
                lat.size(), static_cast<double>(lat.size()) / load_s,
                static_cast<unsigned long long>(load.statusErrors()), polarig::bench::percentile(lat, 50) / 1e3,
                polarig::bench::percentile(lat, 99) / 1e3, polarig::bench::percentile(lat, 100) / 1e3);
    if (paced_hz > 0) {
      char name[48];
      std::snprintf(name, sizeof name, "paced %g Hz", paced_hz);
      printPhase(name, paced);
      std::printf("rig.status, 32 pollers at %g Hz each (%zu calls, %.0f/s, %llu errors): p50 %.3f ms, p99 %.3f ms, "
                  "max %.3f ms\n",
                  paced_hz, paced_lat.size(), static_cast<double>(paced_lat.size()) / paced_s,
                  static_cast<unsigned long long>(paced_errors), polarig::bench::percentile(paced_lat, 50) / 1e3,
                  polarig::bench::percentile(paced_lat, 99) / 1e3, polarig::bench::percentile(paced_lat, 100) / 1e3);
    }
    std::printf("events read by the 16 readers: %llu; events.dropped notices: %llu; daemon events_dropped: %s\n",
                static_cast<unsigned long long>(load.eventsRead()),
                static_cast<unsigned long long>(load.droppedNotices()),
                status ? (*status)["counters"].value("events_dropped", json(0)).dump().c_str() : "?");
    std::printf("daemon RSS: %.1f MiB before, %.1f MiB after the quiet takes, %.1f MiB after the loaded takes "
                "(peak %.1f MiB)\n",
                rss_before / 1024.0, rss_quiet / 1024.0, rss_loaded / 1024.0, rssKiB(pid, "VmHWM:") / 1024.0);
    double worst_slip = 0;
    for (double s : loaded.slips_ms) worst_slip = std::max(worst_slip, s);
    const bool pass = !loaded.ratios.empty() && loaded.failed == 0 && l <= 1.05 && worst_slip <= 2.0 &&
                      polarig::bench::percentile(lat, 99) <= 1000.0;
    std::printf("targets: loaded median <= 1.05, largest slip <= 2 ms, rig.status p99 <= 1 ms: %s\n",
                pass ? "within targets" : "OUTSIDE targets");
    rc = 0;
  }();
  ::kill(pid, SIGTERM);
  int st = 0;
  for (int i = 0; i < 600 && ::waitpid(pid, &st, WNOHANG) != pid; ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(25));
  if (::waitpid(pid, &st, WNOHANG) == 0) {
    ::kill(pid, SIGKILL);
    ::waitpid(pid, &st, 0);
  }
  if (rc == 0) fs::remove_all(dir);
  else std::fprintf(stderr, "left %s for inspection\n", dir.c_str());
  return rc;
}
