// The device kit: what every device role shares. A framework-owned wrapper
// (Device and the role classes derived from it) owns the back end, checks its
// state before every call, catches what it throws, counts and logs; back ends
// implement only their role's hooks.
//
// Device states, and what is physical in each:
//   Closed        nothing open; the back end holds no handle.
//   Ok            open and configured; ready to take commands.
//   Fault         an operation failed (timeout, bad read-back, exception). The
//                 device stays open; the one way out is recover(), which asks
//                 the back end to re-check itself and returns to Ok.
//   Disconnected  the link is gone; recover() reconnects and re-applies config.
// Thread-safety: thread-safe (the wrapper serialises calls into its back end).
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <map>
#include <mutex>
#include <string>

#include <nlohmann/json.hpp>

#include "polarig/common/clock.h"
#include "polarig/common/pi_mutex.h"
#include "polarig/common/result.h"

namespace polarig::drivers {

enum class DeviceKind { Camera, Light, Polarizer, Trigger };
enum class DeviceState { Closed, Ok, Fault, Disconnected };

std::string toString(DeviceKind k);
std::string toString(DeviceState s);  // wire names: "ok", "fault", "disconnected"

// What the planner and the sequencer's waits need from a device, from config.
struct DeviceTiming {
  TimeNs latency_ns = 0;   // settle / switch / trigger-to-exposure, by role
  TimeNs timeout_ns = 100 * kMillisecond;  // how long a wait on it may overrun
};

// Named monotonic counters, readable while the device works.
class Counters {
 public:
  void add(const std::string& name, std::uint64_t n = 1);
  void set(const std::string& name, std::uint64_t v);
  std::uint64_t get(const std::string& name) const;
  nlohmann::json toJson() const;

 private:
  mutable std::mutex mutex_;
  std::map<std::string, std::uint64_t> values_;
};

// Hooks every back end implements, whatever its role.
class BackendBase {
 public:
  virtual ~BackendBase() = default;
  virtual Status open() = 0;
  virtual void close() = 0;
  // Re-checks (and for a lost link, reconnects and re-applies config).
  virtual Status recover() { return {}; }
  // Static facts for devices.list: model, serial, address, capabilities.
  virtual nlohmann::json info() const { return nlohmann::json::object(); }
  // Back-end counters beyond the wrapper's own (stream statistics etc.).
  virtual nlohmann::json counters() const { return nlohmann::json::object(); }
  // Fault injection: only simulated back ends support it.
  virtual Status injectFault(const std::string& fault, int count);
  // True when the back end reports a lost link (checked after failures and
  // polled by the LinkSupervisor): must be cheap and must not block.
  virtual bool disconnected() const { return false; }
  // An active check of the link, bounded in time (a GigE camera: one GVCP
  // read with its retries). Asked when a frame goes missing, where waiting
  // for a periodic watchdog would let the take re-shoot into a dead link.
  // True: the link answers.
  virtual bool probeLink() { return !disconnected(); }
};

// Called by a device when its state changes: (device id, new state, reason).
using StateListener = std::function<void(const std::string&, DeviceState, const std::string&)>;

class Device {
 public:
  Device(std::string id, DeviceKind kind, std::string backend_name, DeviceTiming timing);
  virtual ~Device() = default;
  Device(const Device&) = delete;
  Device& operator=(const Device&) = delete;

  const std::string& id() const { return id_; }
  DeviceKind kind() const { return kind_; }
  const std::string& backendName() const { return backend_name_; }
  bool isSimulated() const { return backend_name_ == "sim"; }
  DeviceState state() const { return state_.load(); }
  const DeviceTiming& timing() const { return timing_; }
  Counters& counters() { return counters_; }

  Status open();
  void close();
  Status recover();
  Status injectFault(const std::string& fault, int count);
  void setStateListener(StateListener l);
  // Asks the back end whether its link is up; a lost link moves the device to
  // Disconnected. (A camera's lost stream shows only as frames that stop.)
  bool linkUp();
  // Like linkUp(), but asks the back end to check actively (probeLink()).
  bool checkLink();

  // {id, kind, backend, state, info, counters} as devices.list returns it.
  nlohmann::json describe() const;

 protected:
  virtual BackendBase& backendBase() = 0;
  virtual const BackendBase& backendBase() const = 0;

  // Runs one back-end call under the wrapper's rules: state must be Ok,
  // exceptions become errors, failures are counted and move the state to
  // Fault (or Disconnected when the back end says the link is gone).
  Status guarded(const char* op, const std::function<Status()>& call);
  void setState(DeviceState s, const std::string& reason);

  // Priority-inheriting: the real-time take thread calls through it while
  // link checks and requests on normal threads do too.
  mutable PiMutex call_mutex_;

 private:
  std::string id_;
  DeviceKind kind_;
  std::string backend_name_;
  DeviceTiming timing_;
  std::atomic<DeviceState> state_{DeviceState::Closed};
  Counters counters_;
  std::mutex listener_mutex_;
  StateListener listener_;
};

}  // namespace polarig::drivers
