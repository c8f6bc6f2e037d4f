// Sequencer timing on the simulated rig set to a realistic stage: 5 ms
// exposure, 10 ms readout, 1 ms light settle, 20 ms polarizer switch. Runs
// takes of polarized-gradient-15 end to end (frames written to disk by the
// frame writer, as in the daemon) and reports actual take time over the
// planned critical path, and the trigger deadline error.
//
//   build/release/bin/sequencer_bench [--takes N] [--dir DIR]
#include <unistd.h>

#include <condition_variable>
#include <cstdio>
#include <filesystem>
#include <mutex>

#include <CLI/CLI.hpp>
#include <spdlog/spdlog.h>

#include "bench_util.h"
#include "polarig/config/rig_config.h"
#include "polarig/sequencer/sequencer.h"
#include "polarig/sim/backends.h"
#include "polarig/storage/frame_writer.h"

using namespace polarig;
namespace fs = std::filesystem;

namespace {

// Hands frames to the frame writer, collects the timing of each take.
class Collector final : public sequencer::TakeObserver {
 public:
  Collector(storage::FrameWriter& writer, fs::path dir) : writer_(writer), dir_(std::move(dir)) {}
  void onTakeStarted(const sequencer::Plan&, TimeNs) override {}
  void onShotCaptured(sequencer::ShotCapture&& s) override {
    trigger_error_us.push_back(static_cast<double>(s.trigger_ns - s.trigger_deadline_ns) / 1e3);
    for (auto& f : s.frames) {
      const fs::path p = dir_ / (f.camera + "_" + s.spec.fileStem(s.index) + ".pgm");
      writer_.write(std::move(f), p, [](storage::WrittenFrame) {});
    }
  }
  void onShotFailed(int, int, const Error& e) override { failures.push_back(e.message); }
  void onTakeEnded(const sequencer::TakeOutcome& o) override {
    std::lock_guard<std::mutex> g(m_);
    outcome = o;
    ended = true;
    cv_.notify_all();
  }
  sequencer::TakeOutcome waitEnd() {
    std::unique_lock<std::mutex> lock(m_);
    cv_.wait_for(lock, std::chrono::seconds(30), [&] { return ended; });
    ended = false;
    return outcome;
  }

  std::vector<double> trigger_error_us;
  std::vector<std::string> failures;

 private:
  storage::FrameWriter& writer_;
  fs::path dir_;
  std::mutex m_;
  std::condition_variable cv_;
  bool ended = false;
  sequencer::TakeOutcome outcome;
};

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"sequencer timing benchmark"};
  int takes = 20;
  std::string dir = (fs::temp_directory_path() / ("polarig-seqbench-" + std::to_string(getpid()))).string();
  app.add_option("--takes", takes, "takes to run");
  app.add_option("--dir", dir, "where frames are written (same disk as a real session)");
  CLI11_PARSE(app, argc, argv);
  std::setvbuf(stdout, nullptr, _IOLBF, 0);  // progress lines show up when piped
  spdlog::set_level(spdlog::level::warn);

  config::RigConfig cfg = config::loadEmbeddedRig();
  for (auto& d : cfg.devices) {
    if (d.kind == drivers::DeviceKind::Camera) {
      d.params["exposure_ms"] = 5;
      d.params["readout_ms"] = 10;
    }
    if (d.kind == drivers::DeviceKind::Light) d.timing.latency_ns = msToNs(1);
    if (d.kind == drivers::DeviceKind::Polarizer) d.timing.latency_ns = msToNs(20);
  }
  Clock& clock = SteadyClock::instance();
  bench::SimRig sim = bench::openSimRig(cfg, cfg.devices);
  if (!sim.rig) return 1;
  drivers::Rig& rig = *sim.rig;
  fs::create_directories(dir);
  storage::FrameWriter writer({storage::FrameFormat::Pgm, 2, true});
  sequencer::Sequencer seq(rig, clock, cfg.sequencer);
  if (auto st = seq.start(); !st) {
    std::fprintf(stderr, "start: %s\n", st.error().message.c_str());
    return 1;
  }
  const CaptureProtocol protocol = cfg.protocols.at("polarized-gradient-15");
  Collector collector(writer, dir);
  std::vector<double> ratios, planned_ms, actual_ms;
  int failed = 0;
  for (int i = 0; i < takes; ++i) {
    if (auto st = seq.startTake({"bench-" + std::to_string(i), protocol, false}, &collector); !st) {
      std::fprintf(stderr, "take %d: %s\n", i, st.error().message.c_str());
      return 1;
    }
    const auto o = collector.waitEnd();
    seq.waitIdle(clock.now() + 5 * kSecond);
    writer.drain();
    if (o.status != sequencer::TakeStatus::Complete) {
      ++failed;
      continue;
    }
    const double actual = static_cast<double>(o.ended_ns - o.started_ns);
    ratios.push_back(actual / static_cast<double>(o.plan.duration_ns));
    planned_ms.push_back(nsToMs(o.plan.duration_ns));
    actual_ms.push_back(actual / 1e6);
  }
  seq.shutdown();
  rig.closeAll();
  fs::remove_all(dir);

  const auto& e = collector.trigger_error_us;
  std::printf("sequencer benchmark: %d takes of polarized-gradient-15, 2 sim cameras 1024x768, frames to %s\n",
              takes, dir.c_str());
  std::printf("machine: %s\n", bench::machineLine().c_str());
  std::printf("rig: exposure 5 ms, readout 10 ms, light settle 1 ms, polarizer switch 20 ms\n");
  std::printf("takes complete: %zu, failed: %d, shots re-shot: %zu\n", ratios.size(), failed,
              collector.failures.size());
  std::printf("planned critical path: median %.2f ms\n", bench::median(planned_ms));
  std::printf("actual take time:      median %.2f ms (max %.2f)\n", bench::median(actual_ms),
              bench::percentile(actual_ms, 100));
  std::printf("actual / planned:      median %.4f, max %.4f   (target <= 1.05)\n", bench::median(ratios),
              bench::percentile(ratios, 100));
  std::printf("trigger deadline error over %zu shots: p50 %.1f us, p99 %.1f us, max %.1f us   (target p99 < 1000 us)\n",
              e.size(), bench::percentile(e, 50), bench::percentile(e, 99), bench::percentile(e, 100));
  const bool pass = !ratios.empty() && bench::median(ratios) <= 1.05 && bench::percentile(e, 99) < 1000.0;
  std::printf("result: %s\n", pass ? "within targets" : "OUTSIDE targets");
  return 0;
}
