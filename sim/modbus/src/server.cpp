#include "polarig/sim/modbus/server.h"

#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <netinet/in.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <limits>

#include <modbus/modbus.h>
#include <spdlog/spdlog.h>

namespace polarig::sim::modbus {
namespace mb = drivers::modbus;
using mb::Reg;
namespace {

constexpr int kRead = 1;
constexpr int kWrite = 2;
constexpr int kPollMs = 50;  // longest sleep of the server thread without a wake-up

std::uint16_t be16(const std::uint8_t* p) { return static_cast<std::uint16_t>((p[0] << 8) | p[1]); }

}  // namespace

ControllerServer::ControllerServer(std::shared_ptr<World> world, ServerOptions options)
    : world_(std::move(world)), opt_(std::move(options)) {}

Result<std::unique_ptr<ControllerServer>> ControllerServer::startTcp(std::shared_ptr<World> world,
                                                                     const std::string& address, int port,
                                                                     ServerOptions options) {
  std::unique_ptr<ControllerServer> s(new ControllerServer(std::move(world), std::move(options)));
  s->address_ = address;
  s->port_ = port;
  Status st = s->init();
  if (!st) return std::move(st).error();
  return s;
}

Result<std::unique_ptr<ControllerServer>> ControllerServer::startRtu(std::shared_ptr<World> world,
                                                                     const std::string& tty, int baud,
                                                                     ServerOptions options) {
  std::unique_ptr<ControllerServer> s(new ControllerServer(std::move(world), std::move(options)));
  s->rtu_ = true;
  s->tty_ = tty;
  s->baud_ = baud;
  Status st = s->init();
  if (!st) return std::move(st).error();
  return s;
}

Status ControllerServer::init() {
  const mb::RegisterMap& m = opt_.map;
  led_count_ = world_->leds().size();
  for (Reg r : {Reg::Status, Reg::DirectBase, Reg::PatternApply})
    if (!m.has(r))
      return makeError(ErrorCode::InvalidParams, "bad_config",
                       std::string("sim modbus: the map needs register ") + mb::RegisterMap::name(r));
  if (m.has(Reg::TableBase) &&
      m.at(Reg::TableBase) + opt_.table_capacity * led_count_ > 65536)
    return makeError(ErrorCode::InvalidParams, "bad_config",
                     "sim modbus: " + std::to_string(opt_.table_capacity) + " entries of " +
                         std::to_string(led_count_) + " LEDs do not fit above table_base");
  // Every pattern the World can render, as the registers a master would write.
  std::vector<Pattern> pats = {Pattern::dark(), Pattern::full()};
  for (int a = 0; a < 3; ++a)
    for (int sgn : {1, -1}) pats.push_back(Pattern::gradient(a, sgn));
  for (std::size_t i = 0; i < led_count_; ++i) pats.push_back(Pattern::point(static_cast<int>(i)));
  for (const Pattern& p : pats) {
    const std::vector<float> f = p.intensities(world_->leds());
    std::vector<std::uint16_t> v(f.size());
    for (std::size_t i = 0; i < f.size(); ++i) v[i] = mb::intensityToRegister(f[i]);
    candidates_.emplace_back(p, std::move(v));
  }

  mapping_ = modbus_mapping_new_start_address(0, 0, 0, 0, 0, 65536, 0, 0);
  if (!mapping_) return makeError(ErrorCode::Internal, "no_memory", "sim modbus: cannot allocate the register bank");
  auto set = [&](Reg r, std::uint16_t v) {
    if (m.has(r)) mapping_->tab_registers[m.at(r)] = v;
  };
  set(Reg::MapVersion, mb::kMapVersion);
  set(Reg::LedCount, static_cast<std::uint16_t>(led_count_));
  set(Reg::TableCapacity, static_cast<std::uint16_t>(m.has(Reg::TableBase) ? opt_.table_capacity : 0));
  set(Reg::LivePattern, mb::kNoEntry);
  set(Reg::AdvanceDelay, static_cast<std::uint16_t>(std::min<TimeNs>(opt_.advance_delay_ns / (100 * kMicrosecond), 65535)));

  ctx_ = rtu_ ? modbus_new_rtu(tty_.c_str(), baud_, 'N', 8, 1)
              : modbus_new_tcp(address_.c_str(), port_);
  if (!ctx_)
    return makeError(ErrorCode::InvalidParams, "bad_config", std::string("sim modbus: ") + modbus_strerror(errno));
  modbus_set_slave(ctx_, opt_.unit);
  // Bounds the read of the rest of a request once its first byte is in.
  modbus_set_indication_timeout(ctx_, 0, 500'000);
  modbus_set_byte_timeout(ctx_, 0, 50'000);
  wake_fd_ = eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);
  if (wake_fd_ < 0) return makeError(ErrorCode::Internal, "eventfd", "sim modbus: eventfd failed");
  {
    std::lock_guard<std::mutex> g(mutex_);
    Status st = openEndpointLocked();
    if (!st) return st;
  }
  trigger_token_ = world_->addTriggerListener([this](TimeNs t) { onPulse(t); });
  thread_ = std::thread([this] { run(); });
  return {};
}

ControllerServer::~ControllerServer() {
  stop();
  if (ctx_) {
    modbus_set_socket(ctx_, -1);  // the fds are ours and already closed
    modbus_free(ctx_);
  }
  if (mapping_) modbus_mapping_free(mapping_);
  if (wake_fd_ >= 0) ::close(wake_fd_);
}

void ControllerServer::stop() {
  if (trigger_token_) {
    world_->removeTriggerListener(trigger_token_);
    trigger_token_ = 0;
  }
  stopping_ = true;
  wake();
  if (thread_.joinable()) thread_.join();
  std::lock_guard<std::mutex> g(mutex_);
  closeEndpointLocked();
}

void ControllerServer::wake() {
  if (wake_fd_ < 0) return;
  const std::uint64_t one = 1;
  [[maybe_unused]] const ssize_t n = ::write(wake_fd_, &one, sizeof one);
}

Status ControllerServer::openEndpointLocked() {
  if (rtu_) {
    if (modbus_connect(ctx_) == -1)
      return makeError(ErrorCode::DeviceFault, "disconnected",
                       "sim modbus: cannot open " + tty_ + ": " + modbus_strerror(errno));
    tty_fd_ = modbus_get_socket(ctx_);
    modbus_flush(ctx_);  // what a master sent while we were gone is not for us
  } else {
    modbus_set_socket(ctx_, -1);
    // libmodbus listens on the port the context was made with; port 0 means
    // any, so a re-listen after vanish() reuses the one the kernel picked.
    if (port_ != 0 && listen_fd_ < 0) {
      modbus_free(ctx_);
      ctx_ = modbus_new_tcp(address_.c_str(), port_);
      modbus_set_slave(ctx_, opt_.unit);
      modbus_set_indication_timeout(ctx_, 0, 500'000);
      modbus_set_byte_timeout(ctx_, 0, 50'000);
    }
    listen_fd_ = modbus_tcp_listen(ctx_, 16);
    if (listen_fd_ < 0)
      return makeError(ErrorCode::DeviceFault, "disconnected",
                       "sim modbus: cannot listen on " + address_ + ":" + std::to_string(port_) + ": " +
                           modbus_strerror(errno));
    sockaddr_in sa{};
    socklen_t len = sizeof sa;
    if (getsockname(listen_fd_, reinterpret_cast<sockaddr*>(&sa), &len) == 0) port_ = ntohs(sa.sin_port);
  }
  up_ = true;
  return {};
}

void ControllerServer::closeEndpointLocked() {
  for (int fd : clients_) ::close(fd);
  if (!clients_.empty()) counters_.add("connections_closed", clients_.size());
  clients_.clear();
  if (listen_fd_ >= 0) ::close(listen_fd_);
  listen_fd_ = -1;
  if (rtu_ && tty_fd_ >= 0) modbus_close(ctx_);
  tty_fd_ = -1;
  if (ctx_) modbus_set_socket(ctx_, -1);
  up_ = false;
}

void ControllerServer::failNext(int code, int count, std::optional<std::uint16_t> address) {
  std::lock_guard<std::mutex> g(mutex_);
  fail_code_ = code;
  fail_count_ = count;
  fail_address_ = address;
}

void ControllerServer::silence(int count) {
  std::lock_guard<std::mutex> g(mutex_);
  silent_ = count;
}

Status ControllerServer::vanish() {
  std::unique_lock<std::mutex> g(mutex_);
  want_up_ = false;
  wake();
  if (!cv_.wait_for(g, std::chrono::seconds(2), [&] { return !up_; }))
    return makeError(ErrorCode::Internal, "timeout", "sim modbus: the server thread did not close within 2 s");
  return {};
}

Status ControllerServer::reappear(bool power_cycled) {
  std::unique_lock<std::mutex> g(mutex_);
  if (power_cycled) {
    const mb::RegisterMap& m = opt_.map;
    std::uint16_t* r = mapping_->tab_registers;
    std::fill(r + m.at(Reg::DirectBase), r + m.at(Reg::DirectBase) + led_count_, 0);
    if (m.has(Reg::TableBase))
      std::fill(r + m.at(Reg::TableBase), r + m.at(Reg::TableBase) + opt_.table_capacity * led_count_, 0);
    for (Reg x : {Reg::TableEntries, Reg::PatternSelect, Reg::PolarizerTarget})
      if (m.has(x)) r[m.at(x)] = 0;
    sequencing_ = false;
    live_entry_ = mb::kNoEntry;
    advance_due_ = -1;
    fault_word_ = 0;
    counters_.add("power_cycles");
  }
  want_up_ = true;
  endpoint_error_.clear();
  wake();
  if (!cv_.wait_for(g, std::chrono::seconds(2), [&] { return up_ || !endpoint_error_.empty(); }))
    return makeError(ErrorCode::Internal, "timeout", "sim modbus: the server thread did not reopen within 2 s");
  if (!up_) return makeError(ErrorCode::DeviceFault, "disconnected", endpoint_error_);
  return {};
}

void ControllerServer::setFaultWord(std::uint16_t bits) {
  std::lock_guard<std::mutex> g(mutex_);
  fault_word_ = bits;
}

void ControllerServer::jamNextMoves(int count) {
  std::lock_guard<std::mutex> g(mutex_);
  jam_ = count;
}

std::uint16_t ControllerServer::readRegister(std::uint16_t address) {
  std::lock_guard<std::mutex> g(mutex_);
  refreshLocked(world_->clock().now());
  return mapping_->tab_registers[address];
}

void ControllerServer::refreshLocked(TimeNs now) {
  const mb::RegisterMap& m = opt_.map;
  std::uint16_t* r = mapping_->tab_registers;
  const PolarizerState pol = world_->polarizerAt(now);
  std::uint16_t status = mb::kStatusReady;
  if (fault_word_) status |= mb::kStatusFault;
  if (sequencing_) status |= mb::kStatusSequencing;
  if (pol.in_position) status |= mb::kStatusInPosition;
  if (now >= last_light_change_ + last_settle_) status |= mb::kStatusLightSettled;
  r[m.at(Reg::Status)] = status;
  if (m.has(Reg::Fault)) r[m.at(Reg::Fault)] = fault_word_;
  if (m.has(Reg::PulseCount)) r[m.at(Reg::PulseCount)] = pulse_count_;
  if (m.has(Reg::PolarizerInPosition)) r[m.at(Reg::PolarizerInPosition)] = pol.in_position ? 1 : 0;
  if (m.has(Reg::LivePattern)) r[m.at(Reg::LivePattern)] = live_entry_;
}

// Which accesses an address allows: kRead | kWrite, 0 when nothing is there.
int ControllerServer::accessAt(std::uint16_t a) const {
  const mb::RegisterMap& m = opt_.map;
  if (a >= m.at(Reg::DirectBase) && a < m.at(Reg::DirectBase) + led_count_) return kRead | kWrite;
  if (m.has(Reg::TableBase) && a >= m.at(Reg::TableBase) &&
      a < m.at(Reg::TableBase) + opt_.table_capacity * led_count_)
    return kRead | kWrite;
  for (std::size_t i = 0; i < static_cast<std::size_t>(Reg::DirectBase); ++i) {
    const Reg r = static_cast<Reg>(i);
    if (!m.has(r) || m.at(r) != a) continue;
    switch (r) {
      case Reg::Fault: case Reg::Strobe: case Reg::PolarizerTarget: case Reg::PatternSelect:
      case Reg::TableEntries: case Reg::PatternApply: case Reg::AdvanceDelay:
        return kRead | kWrite;
      default:
        return kRead;
    }
  }
  return 0;
}

void ControllerServer::run() {
  // A real controller answers on dedicated hardware; on a loaded 2-core host
  // a normally scheduled thread can be several milliseconds late to a strobe,
  // which moves the simulated exposure out of the shot's window. Best effort,
  // like the sequencer's take thread.
  if (opt_.realtime_priority > 0) {
    sched_param param{};
    param.sched_priority = opt_.realtime_priority;
    if (const int rc = pthread_setschedparam(pthread_self(), SCHED_FIFO, &param); rc != 0)
      spdlog::info("sim modbus: controller thread without real-time priority ({}); strobe timing may jitter",
                   std::strerror(rc));
  }
  while (!stopping_) {
    {
      std::unique_lock<std::mutex> g(mutex_);
      if (want_up_ != up_) {
        if (want_up_) {
          if (SteadyClock::instance().now() >= reopen_after_) {
            Status st = openEndpointLocked();
            if (!st) {
              endpoint_error_ = st.error().message;
              reopen_after_ = SteadyClock::instance().now() + 100 * kMillisecond;
            }
          }
        } else {
          closeEndpointLocked();
        }
        cv_.notify_all();
      }
    }
    advanceIfDue();
    std::vector<pollfd> fds;
    fds.push_back({wake_fd_, POLLIN, 0});
    if (listen_fd_ >= 0) fds.push_back({listen_fd_, POLLIN, 0});
    if (tty_fd_ >= 0) fds.push_back({tty_fd_, POLLIN, 0});
    for (int fd : clients_) fds.push_back({fd, POLLIN, 0});
    int timeout = kPollMs;
    {
      std::lock_guard<std::mutex> g(mutex_);
      if (advance_due_ >= 0) {
        const TimeNs left = advance_due_ - world_->clock().now();
        timeout = static_cast<int>(std::clamp<TimeNs>(left / kMillisecond, 0, kPollMs));
      }
    }
    const int n = ::poll(fds.data(), fds.size(), timeout);
    if (n <= 0) continue;
    for (const pollfd& p : fds) {
      if (!p.revents) continue;
      if (p.fd == wake_fd_) {
        std::uint64_t v = 0;
        [[maybe_unused]] const ssize_t r = ::read(wake_fd_, &v, sizeof v);
      } else if (p.fd == listen_fd_) {
        const int c = ::accept4(listen_fd_, nullptr, nullptr, SOCK_CLOEXEC);
        if (c < 0) continue;
        if (static_cast<int>(clients_.size()) >= opt_.max_connections) {
          ::close(c);
          counters_.add("connections_refused");
          continue;
        }
        clients_.push_back(c);
        counters_.add("connections_accepted");
      } else if (p.fd == tty_fd_ && (p.revents & (POLLHUP | POLLERR | POLLNVAL))) {
        // The other end of the line is gone (socat died): close rather than
        // spin on a hung-up fd; the loop tries to reopen every 50 ms.
        std::lock_guard<std::mutex> g(mutex_);
        closeEndpointLocked();
        reopen_after_ = SteadyClock::instance().now() + 100 * kMillisecond;
        counters_.add("tty_hangups");
      } else {
        serveOne(p.fd);
      }
    }
  }
}

void ControllerServer::serveOne(int fd) {
  std::uint8_t q[MODBUS_TCP_MAX_ADU_LENGTH];
  modbus_set_socket(ctx_, fd);
  const int rc = modbus_receive(ctx_, q);
  if (rc > 0) {
    handleRequest(q, rc);
    return;
  }
  if (rc == 0) {  // RTU: a frame for another unit
    counters_.add("requests_other_unit");
    return;
  }
  if (rtu_) {  // a garbled frame: drop what is queued and wait for the next
    counters_.add("frames_garbled");
    modbus_flush(ctx_);
    return;
  }
  ::close(fd);  // peer closed or broke the connection
  clients_.erase(std::remove(clients_.begin(), clients_.end(), fd), clients_.end());
  counters_.add("connections_closed");
}

void ControllerServer::handleRequest(const std::uint8_t* q, int len) {
  const int hl = modbus_get_header_length(ctx_);
  counters_.add("requests");
  const int unit = q[hl - 1];
  const int fc = q[hl];
  const bool known = fc == MODBUS_FC_READ_HOLDING_REGISTERS || fc == MODBUS_FC_WRITE_SINGLE_REGISTER ||
                     fc == MODBUS_FC_WRITE_MULTIPLE_REGISTERS;
  if (known && len < hl + 5) {  // libmodbus checks the frame; this guards the parsing below
    counters_.add("requests_malformed");
    return;
  }
  const std::uint16_t addr = known ? be16(q + hl + 1) : 0;
  int count = 1;
  std::vector<std::uint16_t> values;
  if (fc == MODBUS_FC_READ_HOLDING_REGISTERS) {
    count = be16(q + hl + 3);
  } else if (fc == MODBUS_FC_WRITE_SINGLE_REGISTER) {
    values.push_back(be16(q + hl + 3));
  } else if (fc == MODBUS_FC_WRITE_MULTIPLE_REGISTERS) {
    count = be16(q + hl + 3);
    if (len < hl + 6 + 2 * count) count = 0;
    for (int i = 0; i < count && count <= MODBUS_MAX_WRITE_REGISTERS; ++i) values.push_back(be16(q + hl + 6 + 2 * i));
  }

  bool pulse = false;
  TimeNs pulse_t = 0;
  {
    std::lock_guard<std::mutex> g(mutex_);
    auto reply_exception = [&](int code, const char* why) {
      counters_.add("exceptions_sent");
      counters_.add(std::string("exceptions_") + why);
      modbus_reply_exception(ctx_, q, static_cast<unsigned>(code));
    };
    if (silent_ != 0) {
      if (silent_ > 0) --silent_;
      counters_.add("requests_unanswered");
      return;
    }
    // TCP: 0 and 255 mean "this device"; any other id has nobody behind it.
    if (!rtu_ && unit != opt_.unit && unit != 0 && unit != 255) {
      reply_exception(MODBUS_EXCEPTION_GATEWAY_TARGET, "unit");
      return;
    }
    if (!known) {
      reply_exception(MODBUS_EXCEPTION_ILLEGAL_FUNCTION, "function");
      return;
    }
    const int max = fc == MODBUS_FC_READ_HOLDING_REGISTERS ? MODBUS_MAX_READ_REGISTERS : MODBUS_MAX_WRITE_REGISTERS;
    if (count < 1 || count > max || addr + count > 65536) {
      reply_exception(MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE, "count");
      return;
    }
    if (fail_count_ > 0 && (!fail_address_ || (*fail_address_ >= addr && *fail_address_ < addr + count))) {
      --fail_count_;
      counters_.add("exceptions_injected");
      reply_exception(fail_code_, "injected");
      return;
    }
    const bool write = fc != MODBUS_FC_READ_HOLDING_REGISTERS;
    for (int i = 0; i < count; ++i) {
      const int acc = accessAt(static_cast<std::uint16_t>(addr + i));
      if (!(acc & (write ? kWrite : kRead))) {
        reply_exception(MODBUS_EXCEPTION_ILLEGAL_DATA_ADDRESS, "address");
        return;
      }
    }
    const TimeNs now = world_->clock().now();
    const mb::RegisterMap& m = opt_.map;
    auto is = [&](Reg r, std::uint16_t a) { return m.has(r) && m.at(r) == a; };
    if (write) {
      // Values a register cannot take are refused before anything changes.
      for (int i = 0; i < count; ++i) {
        const auto a = static_cast<std::uint16_t>(addr + i);
        const std::uint16_t v = values[static_cast<std::size_t>(i)];
        const std::uint16_t entries = m.has(Reg::TableEntries) ? mapping_->tab_registers[m.at(Reg::TableEntries)] : 0;
        const bool bad = (is(Reg::PolarizerTarget, a) && v > 1) ||
                         (is(Reg::PatternSelect, a) && v >= entries) ||
                         (is(Reg::TableEntries, a) && v > opt_.table_capacity);
        if (bad) {
          reply_exception(MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE, "value");
          return;
        }
      }
      // Store first, then act in address order, so a block and its commit in
      // one request work; the reply goes out after the world has changed.
      for (int i = 0; i < count; ++i) mapping_->tab_registers[addr + i] = values[static_cast<std::size_t>(i)];
      for (int i = 0; i < count; ++i) {
        const auto a = static_cast<std::uint16_t>(addr + i);
        const std::uint16_t v = values[static_cast<std::size_t>(i)];
        if (is(Reg::PatternApply, a) && v != 0) {
          sequencing_ = false;
          advance_due_ = -1;
          const std::uint16_t* b = mapping_->tab_registers + m.at(Reg::DirectBase);
          recordLocked(std::vector<std::uint16_t>(b, b + led_count_), now);
        } else if (is(Reg::PatternSelect, a)) {
          sequencing_ = true;
          live_entry_ = mb::kNoEntry;
          advance_due_ = -1;
          showTableEntryLocked(v, now);
        } else if (is(Reg::PolarizerTarget, a)) {
          const bool stuck = jam_ > 0;
          if (stuck) {
            --jam_;
            fault_word_ |= mb::kFaultPolarizerJam;
            counters_.add("moves_jammed");
          }
          world_->recordMove(v ? Polarization::Parallel : Polarization::Cross, now, opt_.switch_ns, stuck);
          counters_.add("moves");
        } else if (is(Reg::Strobe, a) && v != 0) {
          pulse = true;
          pulse_t = now;
          counters_.add("strobes");
        } else if (is(Reg::Fault, a) && v == 0) {
          fault_word_ = 0;
        }
      }
    }
    if (!pulse) {
      refreshLocked(now);
      modbus_reply(ctx_, q, len, mapping_);
      counters_.add("replies");
      return;
    }
  }
  // The pulse goes out on the World bus without our lock: our own listener
  // (onPulse) takes it.
  world_->broadcastTrigger(pulse_t);
  std::lock_guard<std::mutex> g(mutex_);
  refreshLocked(world_->clock().now());
  modbus_reply(ctx_, q, len, mapping_);
  counters_.add("replies");
}

// Any trigger pulse on the World bus (our strobe or another trigger device).
void ControllerServer::onPulse(TimeNs t) {
  std::lock_guard<std::mutex> g(mutex_);
  ++pulse_count_;
  counters_.add("pulses_seen");
  if (!sequencing_) return;
  if (advance_due_ >= 0) {
    // The previous advance has not happened: this pulse saw the old entry.
    fault_word_ |= mb::kFaultPulseOverrun;
    counters_.add("pulse_overruns");
  }
  live_entry_ = static_cast<std::uint16_t>(showing_entry_);
  const std::uint16_t delay = opt_.map.has(Reg::AdvanceDelay) ? mapping_->tab_registers[opt_.map.at(Reg::AdvanceDelay)] : 0;
  advance_due_ = t + static_cast<TimeNs>(delay) * 100 * kMicrosecond;
  wake();
}

void ControllerServer::advanceIfDue() {
  std::lock_guard<std::mutex> g(mutex_);
  if (advance_due_ < 0) return;
  const TimeNs now = world_->clock().now();
  if (now < advance_due_) return;
  advance_due_ = -1;
  if (!sequencing_) return;
  const std::uint16_t entries = mapping_->tab_registers[opt_.map.at(Reg::TableEntries)];
  if (entries == 0) return;
  counters_.add("advances");
  showTableEntryLocked((showing_entry_ + 1) % entries, now);  // the table wraps around
}

void ControllerServer::showTableEntryLocked(std::size_t entry, TimeNs now) {
  showing_entry_ = entry;
  const std::uint16_t* b = mapping_->tab_registers + opt_.map.at(Reg::TableBase) + entry * led_count_;
  recordLocked(std::vector<std::uint16_t>(b, b + led_count_), now);
}

void ControllerServer::recordLocked(const std::vector<std::uint16_t>& values, TimeNs now) {
  // The World renders patterns, not vectors: find the pattern these are.
  std::size_t best = 0;
  long long best_err = std::numeric_limits<long long>::max();
  int best_max = 0;
  for (std::size_t c = 0; c < candidates_.size(); ++c) {
    const auto& v = candidates_[c].second;
    long long err = 0;
    int maxd = 0;
    for (std::size_t i = 0; i < values.size(); ++i) {
      const int d = std::abs(static_cast<int>(values[i]) - static_cast<int>(v[i]));
      err += static_cast<long long>(d) * d;
      maxd = std::max(maxd, d);
    }
    if (err < best_err) {
      best_err = err;
      best = c;
      best_max = maxd;
    }
  }
  if (best_max > 2) {  // more than rounding apart: shown as its nearest, and said
    counters_.add("patterns_unmatched");
    spdlog::warn("sim modbus: intensities match no renderable pattern; showing {} (max diff {})",
                 candidates_[best].first.name(), best_max);
  }
  std::vector<float> f(values.size());
  for (std::size_t i = 0; i < values.size(); ++i) f[i] = mb::registerToIntensity(values[i]);
  world_->recordPattern(candidates_[best].first, std::move(f), now, opt_.settle_ns);
  last_light_change_ = now;
  last_settle_ = opt_.settle_ns;
  counters_.add("patterns_recorded");
}

}  // namespace polarig::sim::modbus
