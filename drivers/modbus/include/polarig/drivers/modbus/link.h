// One Modbus connection (TCP socket or RTU serial port) shared by every
// polarig device whose params point at the same endpoint: an RS-485 port can
// only be opened once, and a light, polarizer and strobe are often one
// controller. Every request carries its own unit, timeout and retry policy.
// Thread-safety: thread-safe (one request at a time on the wire).
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"
#include "polarig/drivers/modbus/register_map.h"
#include "polarig/drivers/registry.h"

struct _modbus;  // libmodbus's modbus_t, kept out of this header

namespace polarig::drivers::modbus {

struct LinkParams {
  std::string transport = "tcp";  // "tcp" or "rtu"
  std::string address = "127.0.0.1";
  int port = 502;
  std::string device;  // rtu
  int baud = 115200;
  char parity = 'N';
  int data_bits = 8;
  int stop_bits = 1;
  std::string key() const;      // "tcp:127.0.0.1:1502", "rtu:/dev/ttyUSB0"
  std::string describe() const;  // for messages
};

struct RequestPolicy {
  int unit = 1;
  int response_timeout_ms = 100;
  int byte_timeout_ms = 20;
  int retries = 2;  // further attempts after a timeout or a garbled answer
};

// Everything a back end reads from DeviceConfig.params (docs/backends/modbus.md).
struct ModbusParams {
  LinkParams link;
  RequestPolicy policy;
  RegisterMap map = RegisterMap::defaults();
  int advance_delay_ms = -1;  // light: written to advance_delay at open when >= 0
};

// Checks params; errors name c.where + ".params.<field>". `default_retries`
// differs by role (a strobe is not retried: a lost answer may hide a pulse).
Result<ModbusParams> parseParams(const DeviceConfig& c, int default_retries);

// Per-device request statistics (the link is shared, the counters are not).
struct LinkStats {
  std::atomic<std::uint64_t> requests{0}, retries{0}, timeouts{0}, exceptions{0}, reconnects{0},
      connect_failures{0}, link_errors{0}, last_rtt_us{0}, max_rtt_us{0};
  nlohmann::json toJson() const;
};

// Who is asking: names in errors, the policy, where to count.
struct Requester {
  std::string device;
  RequestPolicy policy;
  LinkStats* stats = nullptr;
};

class Link {
 public:
  // The shared link for these params (created on first use). Fails when
  // another device already uses the endpoint with different line settings.
  static Result<std::shared_ptr<Link>> acquire(const LinkParams& p, const std::string& field);

  explicit Link(LinkParams p);
  ~Link();
  Link(const Link&) = delete;
  Link& operator=(const Link&) = delete;

  const LinkParams& params() const { return params_; }
  // (Re)connects; clears lost(). Counts a reconnect when it was connected before.
  Status connect(const Requester& who);
  // Connects only if never connected (open() of the second device on a link).
  Status ensureConnected(const Requester& who);
  void close();
  // True after a connection error, or a timeout that survived every retry.
  bool lost() const { return lost_.load(); }
  // Bumped on each successful connect: a back end re-applies its config when
  // the link it configured has been replaced since.
  std::uint64_t generation() const { return generation_.load(); }

  Status readRegisters(const Requester& who, std::uint16_t addr, int count, const std::string& name,
                       std::uint16_t* out);
  // Splits into writes of at most 123 registers (the Modbus limit for fc 16).
  Status writeRegisters(const Requester& who, std::uint16_t addr, const std::vector<std::uint16_t>& values,
                        const std::string& name);
  // Function code 6. `sent_ns`, when given, receives the host monotonic time
  // the successful attempt went out.
  Status writeRegister(const Requester& who, std::uint16_t addr, std::uint16_t value,
                       const std::string& name, std::int64_t* sent_ns = nullptr);

 private:
  template <typename Op>
  Status transact(const Requester& who, std::uint16_t addr, const std::string& name, Op&& op,
                  std::int64_t* sent_ns);
  Status connectLocked(const Requester& who);

  LinkParams params_;
  std::mutex mutex_;
  _modbus* ctx_ = nullptr;
  bool connected_ = false;
  bool ever_connected_ = false;
  std::atomic<bool> lost_{false};
  std::atomic<std::uint64_t> generation_{0};
};

}  // namespace polarig::drivers::modbus
