// Small helpers shared by the benchmarks: statistics and the machine line.
#pragma once

#include <sys/resource.h>

#include <algorithm>
#include <fstream>
#include <string>
#include <thread>
#include <cstdio>
#include <memory>
#include <vector>

#include "polarig/config/rig_config.h"
#include "polarig/drivers/registry.h"
#include "polarig/sim/backends.h"

namespace polarig::bench {

inline double percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const double idx = p / 100.0 * static_cast<double>(v.size() - 1);
  const auto lo = static_cast<std::size_t>(idx);
  const std::size_t hi = std::min(lo + 1, v.size() - 1);
  return v[lo] + (v[hi] - v[lo]) * (idx - static_cast<double>(lo));
}

inline double median(std::vector<double> v) { return percentile(std::move(v), 50); }

// "2 cores, Intel Xeon ..., 23 GiB": what the figures were measured on.
inline std::string machineLine() {
  std::ifstream cpu("/proc/cpuinfo");
  std::string line, model = "unknown cpu";
  while (std::getline(cpu, line))
    if (line.rfind("model name", 0) == 0) {
      model = line.substr(line.find(':') + 2);
      break;
    }
  std::ifstream mem("/proc/meminfo");
  std::string key;
  long kb = 0;
  mem >> key >> kb;
  return std::to_string(std::thread::hardware_concurrency()) + " cores, " + model + ", " +
         std::to_string(kb / 1024 / 1024) + " GiB";
}

inline double peakRssMiB() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return static_cast<double>(u.ru_maxrss) / 1024.0;
}

// The simulated rig built and opened from `devices`, as polarigd does; on
// failure prints why and returns null.
struct SimRig {
  std::shared_ptr<sim::World> world;
  std::unique_ptr<drivers::Rig> rig;
};
inline SimRig openSimRig(const config::RigConfig& cfg, const std::vector<drivers::DeviceConfig>& devices) {
  drivers::BackendRegistry registry;
  SimRig out;
  out.world = sim::registerBackends(registry, SteadyClock::instance(), cfg.leds, cfg.sim);
  auto rig = drivers::Rig::build(devices, cfg.leds, registry);
  if (!rig) {
    std::fprintf(stderr, "rig: %s\n", rig.error().message.c_str());
    return out;
  }
  if (auto st = rig.value()->openAll(); !st) {
    std::fprintf(stderr, "open: %s\n", st.error().message.c_str());
    return out;
  }
  out.rig = std::move(rig).value();
  return out;
}

}  // namespace polarig::bench
