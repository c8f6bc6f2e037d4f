#include "polarig/drivers/modbus/link.h"

#include <cerrno>
#include <map>

#include <modbus/modbus.h>
#include <spdlog/spdlog.h>

#include "polarig/common/clock.h"

namespace polarig::drivers::modbus {
namespace {

// Every field params may hold; anything else is a typo worth an error.
const char* const kKnownFields[] = {"transport", "address", "port", "device", "baud", "parity",
                                    "data_bits", "stop_bits", "unit", "response_timeout_ms",
                                    "byte_timeout_ms", "retries", "registers", "advance_delay_ms"};

Result<int> intField(const nlohmann::json& p, const std::string& where, const char* key, int def, int lo,
                     int hi) {
  if (!p.contains(key)) return def;
  const auto& v = p.at(key);
  const std::string f = where + ".params." + key;
  if (!v.is_number_integer()) return paramError(f, "bad_type", f + " must be an integer");
  const long long x = v.get<long long>();
  if (x < lo || x > hi)
    return paramError(f, "out_of_range",
                      f + " must be in " + std::to_string(lo) + ".." + std::to_string(hi) + " (got " +
                          std::to_string(x) + ")");
  return static_cast<int>(x);
}

Result<std::string> stringField(const nlohmann::json& p, const std::string& where, const char* key,
                                std::string def) {
  if (!p.contains(key)) return def;
  const std::string f = where + ".params." + key;
  if (!p.at(key).is_string()) return paramError(f, "bad_type", f + " must be a string");
  return p.at(key).get<std::string>();
}

bool isException(int err) { return err >= EMBXILFUN && err <= EMBXGTAR; }
// Answers that arrived but were garbled or for someone else: worth a retry.
bool isGarbled(int err) {
  return err == EMBBADCRC || err == EMBBADDATA || err == EMBBADSLAVE || err == EMBMDATA || err == EMBBADEXC ||
         err == EMBUNKEXC;
}

std::mutex g_pool_mutex;
std::map<std::string, std::weak_ptr<Link>> g_pool;

}  // namespace

std::string LinkParams::key() const {
  return transport == "tcp" ? "tcp:" + address + ":" + std::to_string(port) : "rtu:" + device;
}

std::string LinkParams::describe() const {
  if (transport == "tcp") return "tcp " + address + ":" + std::to_string(port);
  return "rtu " + device + " " + std::to_string(baud) + " " + std::to_string(data_bits) + parity +
         std::to_string(stop_bits);
}

Result<ModbusParams> parseParams(const DeviceConfig& c, int default_retries) {
  const nlohmann::json& p = c.params;
  const std::string& w = c.where;
  if (!p.is_object()) return paramError(w + ".params", "bad_type", w + ".params must be an object");
  for (const auto& [key, value] : p.items()) {
    bool known = false;
    for (const char* k : kKnownFields) known = known || key == k;
    if (!known)
      return paramError(w + ".params." + key, "unknown_field",
                        w + ".params." + key + ": not a modbus back-end field");
  }
  ModbusParams out;
  auto transport = stringField(p, w, "transport", "tcp");
  if (!transport) return std::move(transport).error();
  if (*transport != "tcp" && *transport != "rtu")
    return paramError(w + ".params.transport", "bad_value",
                      w + ".params.transport must be \"tcp\" or \"rtu\" (got \"" + *transport + "\")");
  out.link.transport = *transport;
  if (out.link.transport == "tcp") {
    auto address = stringField(p, w, "address", "");
    if (!address) return std::move(address).error();
    if (address->empty())
      return paramError(w + ".params.address", "required", w + ".params.address is required for tcp");
    out.link.address = *address;
    auto port = intField(p, w, "port", 502, 1, 65535);
    if (!port) return std::move(port).error();
    out.link.port = *port;
  } else {
    auto device = stringField(p, w, "device", "");
    if (!device) return std::move(device).error();
    if (device->empty())
      return paramError(w + ".params.device", "required", w + ".params.device is required for rtu");
    out.link.device = *device;
    auto baud = intField(p, w, "baud", 115200, 300, 4'000'000);
    if (!baud) return std::move(baud).error();
    out.link.baud = *baud;
    auto parity = stringField(p, w, "parity", "N");
    if (!parity) return std::move(parity).error();
    if (*parity != "N" && *parity != "E" && *parity != "O")
      return paramError(w + ".params.parity", "bad_value", w + ".params.parity must be \"N\", \"E\" or \"O\"");
    out.link.parity = (*parity)[0];
    auto bits = intField(p, w, "data_bits", 8, 5, 8);
    if (!bits) return std::move(bits).error();
    out.link.data_bits = *bits;
    auto stop = intField(p, w, "stop_bits", 1, 1, 2);
    if (!stop) return std::move(stop).error();
    out.link.stop_bits = *stop;
  }
  // Unit 0 is broadcast: nothing answers it, so it cannot be a device address.
  auto unit = intField(p, w, "unit", 1, 1, 247);
  if (!unit) return std::move(unit).error();
  out.policy.unit = *unit;
  auto rto = intField(p, w, "response_timeout_ms", 100, 1, 10'000);
  if (!rto) return std::move(rto).error();
  out.policy.response_timeout_ms = *rto;
  auto bto = intField(p, w, "byte_timeout_ms", 20, 1, 1'000);
  if (!bto) return std::move(bto).error();
  out.policy.byte_timeout_ms = *bto;
  auto retries = intField(p, w, "retries", default_retries, 0, 10);
  if (!retries) return std::move(retries).error();
  out.policy.retries = *retries;
  auto delay = intField(p, w, "advance_delay_ms", -1, -1, 6553);
  if (!delay) return std::move(delay).error();
  out.advance_delay_ms = *delay;
  if (p.contains("registers")) {
    auto map = RegisterMap::fromJson(p.at("registers"), w + ".params.registers");
    if (!map) return std::move(map).error();
    out.map = *map;
  }
  return out;
}

nlohmann::json LinkStats::toJson() const {
  return {{"modbus_requests", requests.load()},       {"modbus_retries", retries.load()},
          {"modbus_timeouts", timeouts.load()},       {"modbus_exceptions", exceptions.load()},
          {"modbus_reconnects", reconnects.load()},   {"modbus_connect_failures", connect_failures.load()},
          {"modbus_link_errors", link_errors.load()}, {"modbus_last_rtt_us", last_rtt_us.load()},
          {"modbus_max_rtt_us", max_rtt_us.load()}};
}

Result<std::shared_ptr<Link>> Link::acquire(const LinkParams& p, const std::string& field) {
  std::lock_guard<std::mutex> g(g_pool_mutex);
  auto& slot = g_pool[p.key()];
  if (auto existing = slot.lock()) {
    const LinkParams& q = existing->params();
    if (q.baud != p.baud || q.parity != p.parity || q.data_bits != p.data_bits || q.stop_bits != p.stop_bits)
      return paramError(field, "conflict",
                        field + ": " + p.describe() + " is already open as " + q.describe() +
                            " by another device");
    return existing;
  }
  auto link = std::make_shared<Link>(p);
  slot = link;
  return link;
}

Link::Link(LinkParams p) : params_(std::move(p)) {}

Link::~Link() {
  close();
  if (ctx_) modbus_free(ctx_);
}

void Link::close() {
  std::lock_guard<std::mutex> g(mutex_);
  if (ctx_ && connected_) modbus_close(ctx_);
  connected_ = false;
}

Status Link::connectLocked(const Requester& who) {
  if (!ctx_) {
    ctx_ = params_.transport == "tcp"
               ? modbus_new_tcp(params_.address.c_str(), params_.port)
               : modbus_new_rtu(params_.device.c_str(), params_.baud, params_.parity, params_.data_bits,
                                params_.stop_bits);
    if (!ctx_)
      return deviceError(who.device, "bad_config",
                         who.device + ": libmodbus refused " + params_.describe() + ": " +
                             modbus_strerror(errno));
  }
  if (connected_) modbus_close(ctx_);
  connected_ = false;
  // libmodbus bounds the TCP connect by the response timeout.
  const int ms = who.policy.response_timeout_ms;
  modbus_set_response_timeout(ctx_, static_cast<std::uint32_t>(ms / 1000),
                              static_cast<std::uint32_t>((ms % 1000) * 1000));
  if (modbus_connect(ctx_) == -1) {
    const int err = errno;
    if (who.stats) ++who.stats->connect_failures;
    lost_ = true;
    return deviceError(who.device, "disconnected",
                       who.device + ": cannot connect to " + params_.describe() + ": " + modbus_strerror(err));
  }
  if (who.stats && ever_connected_) ++who.stats->reconnects;
  connected_ = true;
  ever_connected_ = true;
  lost_ = false;
  ++generation_;
  return {};
}

Status Link::connect(const Requester& who) {
  std::lock_guard<std::mutex> g(mutex_);
  return connectLocked(who);
}

Status Link::ensureConnected(const Requester& who) {
  std::lock_guard<std::mutex> g(mutex_);
  if (connected_ && !lost_) return {};
  return connectLocked(who);
}

template <typename Op>
Status Link::transact(const Requester& who, std::uint16_t addr, const std::string& name, Op&& op,
                      std::int64_t* sent_ns) {
  std::lock_guard<std::mutex> g(mutex_);
  const std::string where = who.device + ": unit " + std::to_string(who.policy.unit) + " " +
                            describeRegister(addr, name);
  // A lost link stays lost until recover() reconnects and re-applies config:
  // quietly reconnecting here would skip that.
  if (lost_ || !connected_)
    return deviceError(who.device, "disconnected",
                       where + ": link to " + params_.describe() + " is down (recover() reconnects)");
  const int attempts = 1 + who.policy.retries;
  std::string last;
  bool timed_out = false;
  for (int a = 0; a < attempts; ++a) {
    if (a > 0 && who.stats) ++who.stats->retries;
    if (!connected_) {
      // The previous attempt dropped the connection to shed a late answer.
      Status st = connectLocked(who);
      if (!st) {
        last = st.error().message;
        continue;
      }
    }
    modbus_set_slave(ctx_, who.policy.unit);
    const int ms = who.policy.response_timeout_ms;
    modbus_set_response_timeout(ctx_, static_cast<std::uint32_t>(ms / 1000),
                                static_cast<std::uint32_t>((ms % 1000) * 1000));
    const int bms = who.policy.byte_timeout_ms;
    modbus_set_byte_timeout(ctx_, static_cast<std::uint32_t>(bms / 1000),
                            static_cast<std::uint32_t>((bms % 1000) * 1000));
    if (who.stats) ++who.stats->requests;
    const std::int64_t t0 = SteadyClock::instance().now();
    const int rc = op(ctx_);
    const int err = errno;
    const std::int64_t t1 = SteadyClock::instance().now();
    if (rc != -1) {
      if (who.stats) {
        const auto us = static_cast<std::uint64_t>((t1 - t0) / 1000);
        who.stats->last_rtt_us = us;
        if (us > who.stats->max_rtt_us) who.stats->max_rtt_us = us;
      }
      if (sent_ns) *sent_ns = t0;
      return {};
    }
    if (isException(err)) {
      if (who.stats) ++who.stats->exceptions;
      // Busy is the one exception that asks to be asked again.
      if (err == EMBXSBUSY && a + 1 < attempts) continue;
      Error e = deviceError(who.device, "modbus_exception", where + ": " + modbus_strerror(err));
      return e;
    }
    if (err == ETIMEDOUT) {
      if (who.stats) ++who.stats->timeouts;
      timed_out = true;
      last = "no answer within " + std::to_string(ms) + " ms";
    } else if (isGarbled(err)) {
      if (who.stats) ++who.stats->link_errors;
      last = modbus_strerror(err);
    } else {
      if (who.stats) ++who.stats->link_errors;
      timed_out = false;
      last = modbus_strerror(err);
    }
    // A late answer to this request must not be taken for the next one's:
    // TCP drops the connection (the next attempt reconnects), RTU flushes.
    if (params_.transport == "tcp") {
      modbus_close(ctx_);
      connected_ = false;
    } else {
      modbus_flush(ctx_);
    }
  }
  lost_ = true;
  if (params_.transport == "tcp" && connected_) {
    modbus_close(ctx_);
    connected_ = false;
  }
  spdlog::warn("{}: link to {} lost after {} attempt(s): {}", where, params_.describe(), attempts, last);
  return deviceError(who.device, timed_out ? "timeout" : "disconnected",
                     where + ": " + last + " (" + std::to_string(attempts) + " attempt(s), " +
                         params_.describe() + ")");
}

Status Link::readRegisters(const Requester& who, std::uint16_t addr, int count, const std::string& name,
                           std::uint16_t* out) {
  return transact(who, addr, name, [&](_modbus* ctx) { return modbus_read_registers(ctx, addr, count, out); },
                  nullptr);
}

Status Link::writeRegisters(const Requester& who, std::uint16_t addr, const std::vector<std::uint16_t>& values,
                            const std::string& name) {
  if (static_cast<std::size_t>(addr) + values.size() > 65536)
    return deviceError(who.device, "bad_config",
                       who.device + ": " + describeRegister(addr, name) + " + " + std::to_string(values.size()) +
                           " registers runs past address 65535");
  for (std::size_t off = 0; off < values.size(); off += MODBUS_MAX_WRITE_REGISTERS) {
    const int n = static_cast<int>(std::min<std::size_t>(MODBUS_MAX_WRITE_REGISTERS, values.size() - off));
    const auto a = static_cast<std::uint16_t>(addr + off);
    Status st = transact(
        who, a, off == 0 ? name : name + "+" + std::to_string(off),
        [&](_modbus* ctx) { return modbus_write_registers(ctx, a, n, values.data() + off); }, nullptr);
    if (!st) return st;
  }
  return {};
}

Status Link::writeRegister(const Requester& who, std::uint16_t addr, std::uint16_t value, const std::string& name,
                           std::int64_t* sent_ns) {
  return transact(who, addr, name, [&](_modbus* ctx) { return modbus_write_register(ctx, addr, value); },
                  sent_ns);
}

}  // namespace polarig::drivers::modbus
