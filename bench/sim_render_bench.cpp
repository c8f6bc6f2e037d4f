// What the sim head costs: per shape (ellipsoid, face), on the embedded rig's
// cam0 (1024x768, lens distortion), the ray cast at open(), the shading of a
// 15-shot take's patterns in prepareTake, the shadow-ray shading of one
// point:N pattern, and the per-frame render in the acquisition thread (what
// the sequencer waits for after readout); and a calibration take's board
// rendering (20 poses) in prepareTake. Medians of --rounds runs.
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <mutex>

#include <CLI/CLI.hpp>

#include "bench_util.h"
#include "polarig/drivers/buffer_pool.h"
#include "polarig/sim/scene.h"
#include "polarig/sim/world.h"

namespace polarig::bench {
namespace {

double msSince(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

struct Figures {
  std::vector<double> raycast_ms, prepare_ms, point_ms, frame_ms, board_ms;
};

void runShape(const std::string& shape, const config::RigConfig& cfg, int rounds, int frames, Figures& out) {
  const drivers::DeviceConfig* cam_cfg = nullptr;
  for (const auto& d : cfg.devices)
    if (d.kind == drivers::DeviceKind::Camera) {
      cam_cfg = &d;
      break;
    }
  nlohmann::json options = cfg.sim;
  options["head"]["shape"] = shape;
  std::vector<Pattern> patterns;
  for (const auto& s : cfg.protocols.at("polarized-gradient-15").shots) patterns.push_back(s.pattern);
  for (int round = 0; round < rounds; ++round) {
    drivers::BackendRegistry registry;
    auto world = sim::registerBackends(registry, SteadyClock::instance(), cfg.leds, options);
    auto cam = registry.makeCamera(*cam_cfg);
    drivers::DeviceConfig light_cfg;
    light_cfg.id = "leds";
    light_cfg.kind = drivers::DeviceKind::Light;
    light_cfg.backend = "sim";
    auto light = registry.makeLight(light_cfg);
    drivers::DeviceConfig trig_cfg = light_cfg;
    trig_cfg.id = "trigger";
    trig_cfg.kind = drivers::DeviceKind::Trigger;
    auto trig = registry.makeTrigger(trig_cfg);
    if (!cam || !light || !trig) {
      std::fprintf(stderr, "cannot build the sim devices\n");
      std::exit(1);
    }
    auto t0 = std::chrono::steady_clock::now();
    if (!cam.value()->open().ok() || !light.value()->open().ok() || !trig.value()->open().ok()) std::exit(1);
    out.raycast_ms.push_back(msSince(t0));
    drivers::TakeContext ctx;
    ctx.patterns = patterns;
    ctx.leds = cfg.leds;
    t0 = std::chrono::steady_clock::now();
    if (!cam.value()->prepareTake(ctx).ok()) std::exit(1);
    out.prepare_ms.push_back(msSince(t0));

    // Frames: fire, wait for delivery; the camera counts its render time.
    std::mutex m;
    std::condition_variable cv;
    int got = 0;
    auto pool = drivers::BufferPool::create(4, cam.value()->model().frameBytes());
    if (!cam.value()->start([&](drivers::Frame&&) {
          std::lock_guard<std::mutex> g(m);
          ++got;
          cv.notify_all();
        }, pool).ok())
      std::exit(1);
    for (int i = 0; i < frames; ++i) {
      (void)light.value()->setPattern(patterns[static_cast<std::size_t>(1 + i % 14)], patterns[1 + i % 14].intensities(cfg.leds));
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
      (void)trig.value()->fire();
      std::unique_lock<std::mutex> lk(m);
      cv.wait_for(lk, std::chrono::seconds(5), [&] { return got > i; });
    }
    cam.value()->stop();
    const nlohmann::json c = cam.value()->counters();
    out.frame_ms.push_back(c.value("render_us_total", 0.0) / 1000.0 / std::max(1.0, c.value("frames_rendered", 1.0)));

    // One point LED with shadow rays (lambertian-3's first LED).
    drivers::TakeContext point = ctx;
    point.patterns = {Pattern::point(48)};
    t0 = std::chrono::steady_clock::now();
    if (!cam.value()->prepareTake(point).ok()) std::exit(1);
    out.point_ms.push_back(msSince(t0));

    if (shape == "ellipsoid") {  // the board does not depend on the head
      drivers::TakeContext board = ctx;
      board.patterns.assign(20, Pattern::full());
      board.board = cfg.protocols.at("charuco-calibration").board;
      t0 = std::chrono::steady_clock::now();
      if (!cam.value()->prepareTake(board).ok()) std::exit(1);
      out.board_ms.push_back(msSince(t0));
    }
    cam.value()->close();
  }
}

}  // namespace
}  // namespace polarig::bench

int main(int argc, char** argv) {
  using namespace polarig;
  CLI::App app{"sim_render_bench: the sim head's rendering cost, ellipsoid vs face"};
  int rounds = 3, frames = 30;
  app.add_option("--rounds", rounds, "rigs built per shape")->check(CLI::Range(1, 100));
  app.add_option("--frames", frames, "frames rendered per round")->check(CLI::Range(1, 10000));
  CLI11_PARSE(app, argc, argv);
  const config::RigConfig cfg = config::loadEmbeddedRig();
  bench::Figures e, f;
  bench::runShape("ellipsoid", cfg, rounds, frames, e);
  bench::runShape("face", cfg, rounds, frames, f);
  using bench::median;
  std::printf("embedded rig cam0, 1024x768 with lens distortion; medians of %d rounds, %d frames each\n", rounds,
              frames);
  std::printf("%-34s %12s %12s %8s\n", "", "ellipsoid", "face", "ratio");
  auto row = [&](const char* name, const std::vector<double>& a, const std::vector<double>& b) {
    std::printf("%-34s %9.2f ms %9.2f ms %7.2fx\n", name, median(a), median(b), median(b) / median(a));
  };
  row("ray cast at open()", e.raycast_ms, f.raycast_ms);
  row("prepareTake, 15-shot patterns", e.prepare_ms, f.prepare_ms);
  row("prepareTake, one point:N", e.point_ms, f.point_ms);
  row("render per frame (acq. thread)", e.frame_ms, f.frame_ms);
  std::printf("%-34s %9.2f ms\n", "prepareTake, board 20 poses", median(e.board_ms));
  std::printf("machine: %s\n", bench::machineLine().c_str());
  return 0;
}
