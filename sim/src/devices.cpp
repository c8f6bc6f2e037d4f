// The sim light, polarizer and trigger: thin front ends that record what they
// were told into the shared World, with fault injection.
#include <memory>
#include <set>

#include "faults.h"
#include "polarig/sim/devices.h"

namespace polarig::sim {
namespace {

constexpr int kSlowFactor = 10;

// What every sim front end shares: its World, its counters and faults, and
// the lifecycle hooks, which only a simulated disconnect can make fail.
template <typename Role>
class SimDevice : public Role {
 public:
  SimDevice(std::shared_ptr<World> world, const drivers::DeviceConfig& c, const char* kind,
            std::set<std::string> faults)
      : world_(std::move(world)), id_(c.id), faults_(c.id, kind, std::move(faults), counters_) {}
  Status configure(const drivers::DeviceConfig& c) { return faults_.armFromConfig(c.params, c.where); }

  Status open() override {
    if (faults_.disconnected()) return faults_.disconnectedError("open");
    return {};
  }
  void close() override {}
  Status recover() override {
    if (faults_.disconnected()) return faults_.disconnectedError("recover");
    return {};
  }
  bool disconnected() const override { return faults_.disconnected(); }
  Status injectFault(const std::string& fault, int count) override { return faults_.arm(fault, count); }
  nlohmann::json counters() const override { return counters_.toJson(); }

 protected:
  std::shared_ptr<World> world_;
  std::string id_;
  drivers::Counters counters_;
  FaultSet faults_;
};

// Light controller. Settle latency = DeviceConfig.timing.latency_ns.
// Thread-safety: thread-safe.
class SimLight final : public SimDevice<drivers::LightBackend> {
 public:
  SimLight(std::shared_ptr<World> world, const drivers::DeviceConfig& c)
      : SimDevice(std::move(world), c, "light", {"timeout", "slow"}), settle_ns_(c.timing.latency_ns) {}
  nlohmann::json info() const override {
    return {{"model", "polarig sim light"}, {"leds", world_->leds().size()},
            {"settle_ms", nsToMs(settle_ns_)}, {"faults_armed", faults_.armedJson()}};
  }

  Status setPattern(const Pattern& pattern, const std::vector<float>& intensities) override {
    if (faults_.disconnected()) return faults_.disconnectedError("set_pattern");
    if (faults_.consume("timeout"))
      return deviceError(id_, "timeout", id_ + ": no reply to set_pattern (simulated timeout)");
    const TimeNs settle = faults_.consume("slow") ? settle_ns_ * kSlowFactor : settle_ns_;
    world_->recordPattern(pattern, intensities, world_->clock().now(), settle);
    counters_.add("patterns_set");
    return {};
  }

 private:
  TimeNs settle_ns_;
};

// Polarizer. Switch time = DeviceConfig.timing.latency_ns.
// Thread-safety: thread-safe.
class SimPolarizer final : public SimDevice<drivers::PolarizerBackend> {
 public:
  SimPolarizer(std::shared_ptr<World> world, const drivers::DeviceConfig& c)
      : SimDevice(std::move(world), c, "polarizer", {"stuck", "timeout", "slow"}),
        switch_ns_(c.timing.latency_ns) {}
  nlohmann::json info() const override {
    return {{"model", "polarig sim polarizer"}, {"switch_ms", nsToMs(switch_ns_)},
            {"faults_armed", faults_.armedJson()}};
  }

  Status moveTo(Polarization target) override {
    if (faults_.disconnected()) return faults_.disconnectedError("move");
    const bool stuck = faults_.consume("stuck");
    const TimeNs w = faults_.consume("slow") ? switch_ns_ * kSlowFactor : switch_ns_;
    world_->recordMove(target, world_->clock().now(), w, stuck);
    counters_.add("moves");
    return {};
  }

  Result<drivers::PolarizerReading> read() override {
    if (faults_.disconnected()) return faults_.disconnectedError("read");
    if (faults_.consume("timeout"))
      return deviceError(id_, "timeout", id_ + ": no reply to read (simulated timeout)");
    const PolarizerState s = world_->polarizerAt(world_->clock().now());
    return drivers::PolarizerReading{s.target, s.in_position};
  }

 private:
  TimeNs switch_ns_;
};

// Trigger output: a pulse on the World's bus. Thread-safety: thread-safe.
class SimTrigger final : public SimDevice<drivers::TriggerBackend> {
 public:
  SimTrigger(std::shared_ptr<World> world, const drivers::DeviceConfig& c)
      : SimDevice(std::move(world), c, "trigger", {"timeout", "drop_pulse"}) {}
  nlohmann::json info() const override {
    return {{"model", "polarig sim trigger"}, {"faults_armed", faults_.armedJson()}};
  }

  Result<TimeNs> fire() override {
    if (faults_.disconnected()) return faults_.disconnectedError("fire");
    if (faults_.consume("timeout"))
      return deviceError(id_, "timeout", id_ + ": no acknowledgement of fire (simulated timeout)");
    const TimeNs t = world_->clock().now();
    // drop_pulse: the host believes it fired, but no camera sees the edge.
    if (!faults_.consume("drop_pulse")) world_->broadcastTrigger(t);
    counters_.add("pulses");
    return t;
  }

};

template <typename Impl, typename Base>
Result<std::unique_ptr<Base>> build(std::shared_ptr<World> world, const drivers::DeviceConfig& c) {
  auto impl = std::make_unique<Impl>(std::move(world), c);
  Status st = impl->configure(c);
  if (!st) return std::move(st).error();
  return std::unique_ptr<Base>(std::move(impl));
}

}  // namespace

Result<std::unique_ptr<drivers::LightBackend>> makeSimLight(std::shared_ptr<World> world,
                                                             const drivers::DeviceConfig& c) {
  return build<SimLight, drivers::LightBackend>(std::move(world), c);
}
Result<std::unique_ptr<drivers::PolarizerBackend>> makeSimPolarizer(
    std::shared_ptr<World> world, const drivers::DeviceConfig& c) {
  return build<SimPolarizer, drivers::PolarizerBackend>(std::move(world), c);
}
Result<std::unique_ptr<drivers::TriggerBackend>> makeSimTrigger(std::shared_ptr<World> world,
                                                                 const drivers::DeviceConfig& c) {
  return build<SimTrigger, drivers::TriggerBackend>(std::move(world), c);
}

}  // namespace polarig::sim
