// A simulated light/polarizer/strobe controller that speaks real Modbus (TCP
// on an address:port, or RTU on a tty) with the default register map of
// docs/backends/modbus.md, and acts on a sim::World as the sim back ends do:
//   pattern_apply      -> World::recordPattern (direct block, with the settle time)
//   polarizer_target   -> World::recordMove; polarizer_in_position from the World
//   strobe             -> a pulse on the World's trigger bus (sim cameras expose)
//   pattern_select     -> sequenced mode: the armed entry shows now; every pulse
//                         on the World bus (from any trigger) latches it as
//                         live_pattern and advance_delay later the next entry shows.
// Intensities are matched back to the Pattern the World can render (dark, full,
// gradients, point:N); an unmatched vector is shown as its nearest and counted.
// Fault injection: exception answers, silence (timeouts), vanishing.
// One thread serves every connection; every wait has a deadline. Needs the
// World on a real-time clock (SteadyClock): advances are scheduled on it.
// Thread-safety: thread-safe.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/result.h"
#include "polarig/drivers/device.h"
#include "polarig/drivers/modbus/register_map.h"
#include "polarig/sim/world.h"

struct _modbus;
struct _modbus_mapping_t;

namespace polarig::sim::modbus {

struct ServerOptions {
  int unit = 1;
  drivers::modbus::RegisterMap map = drivers::modbus::RegisterMap::defaults();
  std::size_t table_capacity = 64;
  TimeNs settle_ns = 1 * kMillisecond;          // light: new pattern fully shown after this
  TimeNs switch_ns = 20 * kMillisecond;         // polarizer travel
  TimeNs advance_delay_ns = 20 * kMillisecond;  // initial advance_delay register
  int max_connections = 8;                      // TCP; more are accepted and closed (counted)
  int realtime_priority = 0;                    // >0: SCHED_FIFO for the server thread, best effort
};

class ControllerServer {
 public:
  // Port 0 picks a free port (see port()).
  static Result<std::unique_ptr<ControllerServer>> startTcp(std::shared_ptr<World> world,
                                                            const std::string& address, int port,
                                                            ServerOptions options = {});
  static Result<std::unique_ptr<ControllerServer>> startRtu(std::shared_ptr<World> world,
                                                            const std::string& tty, int baud,
                                                            ServerOptions options = {});
  ~ControllerServer();
  ControllerServer(const ControllerServer&) = delete;
  ControllerServer& operator=(const ControllerServer&) = delete;

  int port() const { return port_; }
  // Stops the thread and closes everything (also done by the destructor).
  void stop();

  // Fault injection. The next `count` requests that touch `address` (any
  // request when not given) are answered with exception `code` (1..11).
  void failNext(int code, int count, std::optional<std::uint16_t> address = std::nullopt);
  // The next `count` requests are read and never answered; -1: all until silence(0).
  void silence(int count);
  // Closes the listener and every connection (TCP) or the tty (RTU); waits
  // up to 2 s for the server thread to have done it.
  Status vanish();
  // Listens again on the same port (or reopens the tty, discarding what
  // was queued meanwhile). `power_cycled`: the controller lost its memory
  // (blocks and table zeroed, not sequencing, fault word clear).
  Status reappear(bool power_cycled = false);
  // Sets the fault word (status bit 1 follows it).
  void setFaultWord(std::uint16_t bits);
  // Makes the next `count` polarizer moves jam halfway (fault bit polarizer_jam).
  void jamNextMoves(int count);

  // The value a master would read now (dynamic registers refreshed).
  std::uint16_t readRegister(std::uint16_t address);
  nlohmann::json counters() const { return counters_.toJson(); }
  std::uint64_t counter(const std::string& name) const { return counters_.get(name); }

 private:
  ControllerServer(std::shared_ptr<World> world, ServerOptions options);
  Status init();
  Status openEndpointLocked();
  void closeEndpointLocked();
  void run();
  void serveOne(int fd);
  void handleRequest(const std::uint8_t* q, int len);
  void refreshLocked(TimeNs now);
  void onPulse(TimeNs t);
  void advanceIfDue();
  void showTableEntryLocked(std::size_t entry, TimeNs now);
  void recordLocked(const std::vector<std::uint16_t>& values, TimeNs now);
  int accessAt(std::uint16_t a) const;
  void wake();

  std::shared_ptr<World> world_;
  ServerOptions opt_;
  bool rtu_ = false;
  std::string address_;
  std::string tty_;
  int baud_ = 115200;
  std::atomic<int> port_{0};  // rewritten by the server thread on reappear()
  std::size_t led_count_ = 0;

  _modbus* ctx_ = nullptr;
  _modbus_mapping_t* mapping_ = nullptr;
  int listen_fd_ = -1;
  int tty_fd_ = -1;
  std::vector<int> clients_;
  int wake_fd_ = -1;
  int trigger_token_ = 0;

  mutable std::mutex mutex_;  // registers, sequencing state, fault injection
  std::condition_variable cv_;
  bool want_up_ = true;
  bool up_ = false;
  std::string endpoint_error_;
  TimeNs reopen_after_ = 0;  // steady clock: no reopen storm on a hung-up line
  std::atomic<bool> stopping_{false};
  std::thread thread_;

  // Candidate patterns and their register vectors, for decoding intensities.
  std::vector<std::pair<Pattern, std::vector<std::uint16_t>>> candidates_;

  bool sequencing_ = false;
  std::size_t showing_entry_ = 0;
  std::uint16_t live_entry_ = drivers::modbus::kNoEntry;
  TimeNs advance_due_ = -1;
  std::uint16_t pulse_count_ = 0;
  std::uint16_t fault_word_ = 0;
  TimeNs last_light_change_ = 0;
  TimeNs last_settle_ = 0;

  int fail_code_ = 0;
  int fail_count_ = 0;
  std::optional<std::uint16_t> fail_address_;
  int silent_ = 0;
  int jam_ = 0;

  drivers::Counters counters_;
};

}  // namespace polarig::sim::modbus
