// Frame path throughput: 4 simulated cameras at 12 MP (4096 x 3000), 16-bit,
// through the camera buffer pools and the frame writer (PGM, flushed and
// renamed per frame) to disk, against the raw sequential write speed of the
// same disk measured in the same run (one big file, 8 MiB writes, one flush).
// Shots are triggered whenever every camera has a free buffer, so the figure
// is the sustained rate of the path, not of the cameras. Repeats the pair
// `--rounds` times and quotes medians.
//
//   build/release/bin/frame_path_bench [--dir DIR] [--gib G] [--rounds R]
#include <fcntl.h>
#include <unistd.h>

#include <atomic>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <thread>

#include <CLI/CLI.hpp>
#include <spdlog/spdlog.h>

#include "bench_util.h"
#include "polarig/config/rig_config.h"
#include "polarig/sim/backends.h"
#include "polarig/storage/frame_writer.h"

using namespace polarig;
namespace fs = std::filesystem;
using Steady = std::chrono::steady_clock;

namespace {

constexpr int kWidth = 4096, kHeight = 3000, kCameras = 4, kPool = 6;

// Raw sequential write of `bytes` into one file: 8 MiB writes, then fdatasync.
double rawWriteMBps(const fs::path& dir, std::size_t bytes) {
  const fs::path file = dir / "raw.bin";
  std::vector<char> chunk(8 << 20);
  for (std::size_t i = 0; i < chunk.size(); ++i) chunk[i] = static_cast<char>(i * 2654435761u >> 24);
  const auto t0 = Steady::now();
  const int fd = ::open(file.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  std::size_t done = 0;
  while (done < bytes) {
    const ssize_t n = ::write(fd, chunk.data(), chunk.size());
    if (n <= 0) break;
    done += static_cast<std::size_t>(n);
  }
  ::fdatasync(fd);
  ::close(fd);
  const double s = std::chrono::duration<double>(Steady::now() - t0).count();
  fs::remove(file);
  return static_cast<double>(done) / 1e6 / s;
}

struct PathResult {
  double mbps = 0;
  std::uint64_t frames = 0, dropped = 0, errors = 0;
  std::size_t peak_buffers = 0;
};

PathResult framePath(drivers::Rig& rig, const fs::path& dir, std::size_t bytes) {
  storage::FrameWriter writer({storage::FrameFormat::Pgm, 2, true});
  std::atomic<std::uint64_t> arrived{0};
  std::atomic<std::uint64_t> seq{0};
  for (drivers::Camera* c : rig.cameras()) {
    auto st = c->start([&, c](drivers::Frame&& f) {
      arrived.fetch_add(1);
      const fs::path p = dir / (c->id() + "_" + std::to_string(seq.fetch_add(1)) + ".pgm");
      writer.write(std::move(f), p, [](storage::WrittenFrame) {});
    });
    if (!st) throw std::runtime_error(st.error().message);
  }
  const std::size_t frame_bytes = static_cast<std::size_t>(kWidth) * kHeight * 2;
  const std::uint64_t shots = bytes / (frame_bytes * kCameras) + 1;
  const auto t0 = Steady::now();
  for (std::uint64_t s = 0; s < shots; ++s) {
    // Closed loop: trigger only when every camera will have a buffer for the
    // frame when it is read out (buffers in use plus frames still in flight).
    while (true) {
      const std::uint64_t in_flight = s * kCameras - arrived.load();
      bool room = true;
      for (drivers::Camera* c : rig.cameras())
        room = room && c->pool() && c->pool()->inUse() + in_flight < c->pool()->capacity();
      if (room) break;
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
    if (!rig.trigger().fire()) throw std::runtime_error("trigger failed");
    // Leave the cameras their exposure + readout before the next pulse.
    std::this_thread::sleep_for(std::chrono::milliseconds(16));
  }
  auto exhausted = [&] {
    std::uint64_t n = 0;
    for (drivers::Camera* c : rig.cameras()) n += c->pool()->exhausted();
    return n;
  };
  const std::uint64_t exhausted_before = exhausted();
  while (arrived.load() + (exhausted() - exhausted_before) < shots * kCameras &&
         Steady::now() - t0 < std::chrono::seconds(120))
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  writer.drain();
  const double secs = std::chrono::duration<double>(Steady::now() - t0).count();
  PathResult r;
  r.frames = writer.framesWritten();
  r.errors = writer.writeErrors();
  r.mbps = static_cast<double>(writer.bytesWritten()) / 1e6 / secs;
  for (drivers::Camera* c : rig.cameras()) {
    c->stop();
    r.peak_buffers += c->pool()->peakInUse();
  }
  r.dropped = shots * kCameras - arrived.load();
  for (const auto& e : fs::directory_iterator(dir)) fs::remove(e.path());  // outside the timing
  return r;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"frame path throughput benchmark"};
  std::string dir = (fs::current_path() / ("polarig-framebench-" + std::to_string(getpid()))).string();
  double gib = 2.0;
  int rounds = 3;
  app.add_option("--dir", dir, "directory on the disk under test (default: under the current one)");
  app.add_option("--gib", gib, "GiB written per measurement");
  app.add_option("--rounds", rounds, "raw/path pairs to run");
  CLI11_PARSE(app, argc, argv);
  std::setvbuf(stdout, nullptr, _IOLBF, 0);  // progress lines show up when piped
  spdlog::set_level(spdlog::level::warn);
  fs::create_directories(dir);

  config::RigConfig cfg = config::loadEmbeddedRig();
  std::vector<drivers::DeviceConfig> devices;
  drivers::DeviceConfig cam0;
  for (const auto& d : cfg.devices) {
    if (d.kind == drivers::DeviceKind::Camera) cam0 = d;
    else devices.push_back(d);
  }
  for (int i = 0; i < kCameras; ++i) {
    drivers::DeviceConfig c = cam0;
    c.id = "cam" + std::to_string(i);
    c.calibration.width = kWidth;
    c.calibration.height = kHeight;
    c.calibration.cx = kWidth / 2.0;
    c.calibration.cy = kHeight / 2.0;
    c.pool_frames = kPool;
    c.params["render"] = "test_pattern";
    c.params["bit_depth"] = 16;
    c.params["exposure_ms"] = 5;
    c.params["readout_ms"] = 10;
    devices.push_back(c);
  }
  bench::SimRig sim = bench::openSimRig(cfg, devices);
  if (!sim.rig) return 1;
  drivers::Rig& rig = *sim.rig;
  const auto bytes = static_cast<std::size_t>(gib * (1ull << 30));
  std::vector<double> raw, path, ratio;
  PathResult last;
  std::uint64_t dropped = 0, errors = 0;
  for (int r = 0; r < rounds; ++r) {
    raw.push_back(rawWriteMBps(dir, bytes));
    last = framePath(rig, dir, bytes);
    path.push_back(last.mbps);
    ratio.push_back(last.mbps / raw.back());
    dropped += last.dropped;
    errors += last.errors;
    std::printf("round %d: raw %.0f MB/s, frame path %.0f MB/s (%.3f), %llu frames\n", r + 1, raw.back(),
                last.mbps, ratio.back(), static_cast<unsigned long long>(last.frames));
  }
  rig.closeAll();
  fs::remove_all(dir);
  const double pool_mib = static_cast<double>(kCameras * kPool) * kWidth * kHeight * 2 / (1 << 20);
  std::printf("frame path benchmark: %d sim cameras, %dx%d 16-bit (%.1f MB a frame), PGM, fdatasync per frame\n",
              kCameras, kWidth, kHeight, kWidth * kHeight * 2 / 1e6);
  std::printf("machine: %s; disk under %s\n", bench::machineLine().c_str(), dir.c_str());
  std::printf("raw sequential write: median %.0f MB/s\n", bench::median(raw));
  std::printf("frame path written:   median %.0f MB/s\n", bench::median(path));
  std::printf("ratio (median of per-round ratios): %.3f   (target >= 0.8)\n", bench::median(ratio));
  std::printf("frames dropped: %llu, write errors: %llu\n", static_cast<unsigned long long>(dropped),
              static_cast<unsigned long long>(errors));
  std::printf("buffer pools: %.0f MiB (%d x %d frames); peak RSS %.0f MiB\n", pool_mib, kCameras, kPool,
              bench::peakRssMiB());
  return 0;
}
