// Reconstruction speed: one 12 MP camera (4096x3000, 12 bit) of a 15-shot
// polarized-gradient take, an analytic sphere rendered here with the sim's
// sensor noise (4 e-/DN photon noise, 2 DN read noise; the sim's renderer is
// not reachable from the library). Reports the per-pixel work
// (reconstructCamera) in ms, the ratio to a memory-bandwidth bound measured
// in the same run (bytes the per-pixel work reads and writes / memcpy
// bandwidth), the wide normal filter's half-resolution Gaussian against the
// direct one (one map, alternated), and reconstructTake from frames on disk
// to every output file flushed to disk, with the files written during the
// compute (the default) and after it, alternated run by run, medians, with
// the process's CPU time beside the wall time (the machine is shared: the
// 1-minute load average is printed beside every figure). --baseline adds the
// OpenCV path of before 2026-12-17 (cv::imread, EXR zip through
// cv::imencode, one atomic rename and directory sync per file).
//
//   build/release/bin/recon_bench [--runs N] [--threads T] [--dir DIR] [--width W --height H] [--exr C] [--baseline]
#include <sys/resource.h>
#include <unistd.h>

#include <fcntl.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <functional>
#include <optional>
#include <random>
#include <thread>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <vector>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "bench_util.h"
#include "polarig/common/files.h"
#include "polarig/reconstruction/reconstruct.h"
#include "../reconstruction/src/adaptive_filter.h"
#include "../reconstruction/src/gaussian.h"

using namespace polarig;
using namespace polarig::reconstruction;
namespace fs = std::filesystem;

namespace {

// "load 1.23": the 1-minute load average, printed beside every figure (the
// machine is shared; absolute figures under load are inflated).
std::string loadNow() {
  double l = -1;
  if (FILE* f = std::fopen("/proc/loadavg", "r")) {
    if (std::fscanf(f, "%lf", &l) != 1) l = -1;
    std::fclose(f);
  }
  char buf[32];
  std::snprintf(buf, sizeof buf, "load %.2f", l);
  return buf;
}

double nowMs() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

// Frontal pinhole camera at z = 1 m looking at -z (the sim rig's convention).
CameraInfo camera(int w, int h) {
  CameraInfo c;
  c.id = "cam0";
  c.width = w;
  c.height = h;
  c.bit_depth = 12;
  c.black_level = 64;
  c.fx = c.fy = 2900.0 * w / 1024.0;
  c.cx = (w - 1) / 2.0;
  c.cy = (h - 1) / 2.0;
  c.rotation = {1, 0, 0, 0, -1, 0, 0, 0, -1};
  c.translation = {0, 0, 1};
  return c;
}

// A sphere of radius 0.12 m with the sim's closed-form shading and no noise.
std::vector<ShotFrame> renderSphere(const CameraInfo& c) {
  const char* names[] = {"full", "x+", "x-", "y+", "y-", "z+", "z-"};
  std::vector<std::pair<std::string, Polarization>> defs{{"dark", Polarization::Cross}};
  for (Polarization p : {Polarization::Cross, Polarization::Parallel})
    for (const char* n : names) defs.push_back({n, p});
  std::vector<ShotFrame> shots(defs.size());
  for (std::size_t s = 0; s < defs.size(); ++s) {
    shots[s].index = static_cast<int>(s);
    shots[s].pattern = parsePattern(defs[s].first, 0).value();
    shots[s].polarization = defs[s].second;
    shots[s].image.create(c.height, c.width, CV_16UC1);
    shots[s].file = "frames/cam0/" + ShotSpec{shots[s].pattern, shots[s].polarization}.fileStem(static_cast<int>(s)) + ".pgm";
  }
  const double g = 1.2 * (4095 - 64), R = 0.12, m = 40, cm = (m + 1) / (m + 2);
  std::mt19937_64 rng(1);
  std::vector<double> table(65536);  // unit normal deviates, indexed by 16 random bits
  {
    std::normal_distribution<double> unit(0, 1);
    for (double& v : table) v = unit(rng);
  }
  for (int y = 0; y < c.height; ++y)
    for (int x = 0; x < c.width; ++x) {
      // Ray from (0,0,1) through the pixel, in the rig frame (R maps y,z flips).
      double dx = (x - c.cx) / c.fx, dy = -(y - c.cy) / c.fy, dz = -1;
      const double l = std::sqrt(dx * dx + dy * dy + dz * dz);
      dx /= l, dy /= l, dz /= l;
      const double b = dz * 1.0, disc = b * b - (1.0 - R * R);
      double n[3] = {0, 0, 0}, r[3] = {0, 0, 0}, rho = 0, ks = 0;
      const bool hit = disc > 0;
      if (hit) {
        const double t = -b - std::sqrt(disc);
        const double p[3] = {t * dx, t * dy, 1 + t * dz};
        for (int k = 0; k < 3; ++k) n[k] = p[k] / R;
        const double v[3] = {-dx, -dy, -dz};
        const double nv = n[0] * v[0] + n[1] * v[1] + n[2] * v[2];
        for (int k = 0; k < 3; ++k) r[k] = 2 * nv * n[k] - v[k];
        rho = 0.55 + 0.2 * std::sin(40 * p[0]) * std::cos(30 * p[1]);
        ks = 0.12;
      }
      for (std::size_t s = 0; s < shots.size(); ++s) {
        const Pattern& P = shots[s].pattern;
        double a = P.kind == Pattern::Kind::Dark ? 0 : (P.kind == Pattern::Kind::Full ? 1 : 0.5), bn = 0, br = 0;
        if (P.kind == Pattern::Kind::Gradient) {
          bn = 0.5 * P.sign * n[P.axis];
          br = 0.5 * P.sign * r[P.axis];
        }
        double rad = 0.01;
        if (hit && P.kind != Pattern::Kind::Dark)
          rad += rho * (a + 2.0 / 3.0 * bn) / 2 + (shots[s].polarization == Polarization::Parallel ? ks * (a + cm * br) : 0);
        const double dn = g * rad;  // photons: variance dn / 4 (4 e-/DN); read noise 2 DN
        const double noisy = dn + std::sqrt(dn / 4.0 + 4.0) * table[(rng() >> 48) & 0xffff];
        shots[s].image.at<std::uint16_t>(y, x) =
            static_cast<std::uint16_t>(std::clamp(noisy + 64.5, 0.0, 4095.0));
      }
    }
  return shots;
}

double memcpyGBps(std::size_t bytes, int runs) {
  std::vector<char> a(bytes, 1), b(bytes, 2);
  std::vector<double> gbps;
  for (int i = 0; i < runs; ++i) {
    const double t0 = nowMs();
    std::memcpy(b.data(), a.data(), bytes);
    const double ms = nowMs() - t0;
    gbps.push_back(2.0 * static_cast<double>(bytes) / (ms * 1e6));  // read + write
    a[static_cast<std::size_t>(i)] = b[static_cast<std::size_t>(i) + 1];
  }
  return bench::median(gbps);
}

struct IoTimes {
  double total = 0, load = 0, compute = 0, write = 0;
  double cpu = 0;  // CPU time of the process over the call (all threads), ms
};

double cpuMs() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return (u.ru_utime.tv_sec + u.ru_stime.tv_sec) * 1e3 + (u.ru_utime.tv_usec + u.ru_stime.tv_usec) / 1e3;
}

// The path reconstructTake took before 2026-12-17 (main at 966642e), kept here
// as the baseline measured in the same run: frames decoded by cv::imread on
// `threads` threads, the same compute, every map encoded by cv::imencode (EXR
// zip, float) and written by writeFileAtomic (temporary name, fdatasync,
// rename, directory sync), files spread over `threads` threads. Previews are
// left out (they were, and are, small), so the baseline is if anything
// faster than it was.
std::optional<IoTimes> openCvPath(const fs::path& dir, const CameraInfo& cam, const std::vector<ShotFrame>& like,
                                  const ReconOptions& opt) {
  setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0);
  IoTimes t;
  const double t0 = nowMs();
  std::vector<ShotFrame> shots = like;
  std::atomic<std::size_t> next{0};
  auto parallel = [&](std::size_t n, const std::function<void(std::size_t)>& f) {
    next = 0;
    auto work = [&] {
      for (std::size_t i; (i = next.fetch_add(1)) < n;) f(i);
    };
    std::vector<std::thread> pool;
    for (int k = 1; k < opt.threads; ++k) pool.emplace_back(work);
    work();
    for (auto& th : pool) th.join();
  };
  parallel(shots.size(), [&](std::size_t i) {
    shots[i].image = cv::imread((dir / shots[i].file).string(), cv::IMREAD_UNCHANGED);
  });
  for (const auto& s : shots)
    if (s.image.empty()) return std::nullopt;
  const double t1 = nowMs();
  CameraMaps maps;
  if (!reconstructCameraInto(cam, shots, {}, opt, maps)) return std::nullopt;
  const double t2 = nowMs();
  const fs::path out = dir / "recon-opencv";
  fs::remove_all(out);
  fs::create_directories(out);
  const std::vector<int> exr{cv::IMWRITE_EXR_TYPE, cv::IMWRITE_EXR_TYPE_FLOAT, cv::IMWRITE_EXR_COMPRESSION,
                             cv::IMWRITE_EXR_COMPRESSION_ZIP};
  const std::pair<const char*, const cv::Mat*> files[] = {{"normal_diffuse.exr", &maps.normal_diffuse},
                                                          {"normal_specular.exr", &maps.normal_specular},
                                                          {"albedo_diffuse.exr", &maps.albedo_diffuse},
                                                          {"albedo_specular.exr", &maps.albedo_specular},
                                                          {"mask.png", &maps.mask}};
  std::atomic<bool> ok{true};
  parallel(std::size(files), [&](std::size_t i) {
    std::vector<uchar> buf;
    const fs::path p = out / files[i].first;
    const bool is_exr = p.extension() == ".exr";
    if (!cv::imencode(p.extension().string(), *files[i].second, buf, is_exr ? exr : std::vector<int>{}) ||
        !writeFileAtomic(p, std::string_view(reinterpret_cast<const char*>(buf.data()), buf.size()), true))
      ok = false;
  });
  if (!ok || !writeFileAtomic(out / "recon.json", maps.info.dump(2), true) || !syncDirectory(out)) return std::nullopt;
  const double t3 = nowMs();
  t.load = t1 - t0;
  t.compute = t2 - t1;
  t.write = t3 - t2;
  t.total = t3 - t0;
  return t;
}

// Drops the take's frames from the page cache (they are clean: written and
// flushed), so the next decode reads them from the disk.
void dropFromCache(const fs::path& dir) {
  for (const auto& e : fs::recursive_directory_iterator(dir / "frames")) {
    if (!e.is_regular_file()) continue;
    const int fd = ::open(e.path().c_str(), O_RDONLY | O_CLOEXEC);
    if (fd < 0) continue;
    ::fdatasync(fd);
    ::posix_fadvise(fd, 0, 0, POSIX_FADV_DONTNEED);
    ::close(fd);
  }
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"reconstruction benchmark"};
  int runs = 5, threads = 2, width = 4096, height = 3000;
  std::string dir = (fs::temp_directory_path() / ("polarig-reconbench-" + std::to_string(getpid()))).string();
  app.add_option("--runs", runs, "runs per figure (medians)");
  app.add_option("--threads", threads, "ReconOptions::threads");
  app.add_option("--width", width);
  app.add_option("--height", height);
  std::string exr = ReconOptions{}.exr_compression;  // the library default
  app.add_option("--exr", exr, "EXR compression for the I/O figure: none, rle (default), zips, zip, piz");
  app.add_option("--dir", dir, "where the take is written for the I/O figure");
  bool baseline = false;
  app.add_flag("--baseline", baseline, "also time the OpenCV path of before 2026-12-17 (about 20 s a run)");
  CLI11_PARSE(app, argc, argv);

  const CameraInfo cam = camera(width, height);
  std::printf("reconstruction benchmark: 1 camera %dx%d (%.1f MP), 12 bit, polarized-gradient-15 (15 shots), %d threads\n",
              width, height, width * height / 1e6, threads);
  std::printf("machine: %s\n", bench::machineLine().c_str());
  std::printf("command: %s --runs %d --threads %d --width %d --height %d --exr %s%s   [%s]\n", argv[0], runs, threads,
              width, height, exr.c_str(), baseline ? " --baseline" : "", loadNow().c_str());
  const double r0 = nowMs();
  const auto shots = renderSphere(cam);
  std::printf("rendered the take in %.0f ms\n", nowMs() - r0);

  ReconOptions opt;
  opt.threads = threads;
  opt.exr_compression = exr;
  std::vector<double> per_pixel, filter, choice, motion, wall, cold;
  CameraMaps maps;  // reused across runs, as a long-lived worker would
  for (int i = 0; i < runs + 1; ++i) {
    const double t0 = nowMs();
    Status st = reconstructCameraInto(cam, shots, {}, opt, maps);
    const double ms = nowMs() - t0;
    if (!st) {
      std::fprintf(stderr, "reconstructCamera: %s\n", st.error().message.c_str());
      return 1;
    }
    if (i == 0) {  // first run: fresh output memory (page faults)
      cold.push_back(ms);
      continue;
    }
    wall.push_back(ms);
    per_pixel.push_back(maps.info["timing"]["per_pixel_ms"].get<double>());
    motion.push_back(maps.info["timing"]["motion_ms"].get<double>());
    filter.push_back(maps.info["timing"]["normal_filter_ms"].get<double>());
    choice.push_back(maps.info["timing"]["width_choice_ms"].get<double>());
  }
  {
    std::vector<double> fresh;
    for (int i = 0; i < std::max(1, runs / 2); ++i) {
      const double t0 = nowMs();
      auto r = reconstructCamera(cam, shots, {}, opt);
      fresh.push_back(nowMs() - t0);
      if (!r) return 1;
    }
    std::printf("reconstructCamera, fresh output buffers each call: median %.1f ms\n", bench::median(fresh));
  }
  const double px = static_cast<double>(width) * height;
  // Read: 15 shots x 2 bytes; written: 2 normals x 12 + 2 albedos x 4 + mask 1.
  const double bytes = px * (15 * 2 + 2 * 12 + 2 * 4 + 1);
  const double bw = memcpyGBps(512u << 20, std::max(3, runs));
  const double bound_ms = bytes / (bw * 1e6);
  std::printf("memcpy bandwidth (512 MiB, read+write counted): %.2f GB/s\n", bw);
  std::printf("per-pixel work: %.1f MB read+written, bound %.1f ms\n", bytes / 1e6, bound_ms);
  std::printf("per-pixel work (maps + mask): median %.1f ms, ratio to bound %.2f   [%s]\n", bench::median(per_pixel),
              bench::median(per_pixel) / bound_ms, loadNow().c_str());
  std::printf("normal filters (widths chosen per take, %.2f / %.2f px):  median %.1f ms, of which choosing the widths %.1f ms   [%s]\n",
              maps.info["parameters"]["diffuse_normal_sigma_px"].get<double>(),
              maps.info["parameters"]["specular_normal_sigma_px"].get<double>(), bench::median(filter),
              bench::median(choice), loadNow().c_str());
  {
    // A width per region (ReconOptions::per_region_filter) against the
    // per-take filter, alternated in one run so both see the same load.
    ReconOptions regional = opt;
    regional.per_region_filter = true;
    std::vector<double> take_ms, region_ms;
    nlohmann::json regions;
    for (int i = 0; i < runs; ++i)
      for (int which = 0; which < 2; ++which) {
        if (!reconstructCameraInto(cam, shots, {}, which ? regional : opt, maps)) return 1;
        (which ? region_ms : take_ms).push_back(maps.info["timing"]["normal_filter_ms"].get<double>());
        if (which) regions = maps.info["parameters"]["normal_filters"];
      }
    auto filteredAt = [&](const char* m) {
      return regions[m].contains("regions") ? regions[m]["regions"]["filtered_at_px"].dump() : std::string("-");
    };
    std::printf("normal filters, width per region (filtered at diffuse %s, specular %s px): median %.1f ms against "
                "%.1f ms per take, ratio %.2f   [%s]\n",
                filteredAt("diffuse").c_str(), filteredAt("specular").c_str(), bench::median(region_ms),
                bench::median(take_ms), bench::median(region_ms) / bench::median(take_ms), loadNow().c_str());
  }
  std::printf("motion check:                 median %.1f ms   [%s]\n", bench::median(motion), loadNow().c_str());
  std::printf("reconstructCameraInto total (reused buffers): median %.1f ms   (target <= 300 ms)   [%s]\n",
              bench::median(wall), loadNow().c_str());
  {
    // The wide Gaussian against the direct one it replaced, on this take's
    // specular vectors (unnormalised: the filter's real input), alternated.
    ReconOptions raw = opt;
    raw.specular_normal_sigma_px = 0;
    raw.diffuse_normal_sigma_px = 0;
    raw.specular_exponent = false;
    CameraMaps unfiltered;
    if (!reconstructCameraInto(cam, shots, {}, raw, unfiltered)) return 1;
    const double sigma = maps.info["parameters"]["specular_normal_sigma_px"].get<double>();
    std::vector<double> half_res, direct;
    cv::Mat out;
    for (int i = 0; i < std::max(3, runs); ++i) {
      double t0 = nowMs();
      reconstruction::detail::gaussianFilter(unfiltered.normal_specular, out, sigma, threads);
      half_res.push_back(nowMs() - t0);
      const int r = reconstruction::detail::kernelRadius(sigma);
      t0 = nowMs();
      std::vector<std::thread> pool;
      cv::Mat d(unfiltered.normal_specular.size(), CV_32FC3);
      for (int t = 0; t < threads; ++t)
        pool.emplace_back([&, t] {
          const int y0 = d.rows * t / threads, y1 = d.rows * (t + 1) / threads;
          cv::Mat band = d.rowRange(y0, y1);
          cv::GaussianBlur(unfiltered.normal_specular.rowRange(y0, y1), band, cv::Size(2 * r + 1, 2 * r + 1), sigma,
                           sigma, cv::BORDER_REPLICATE);
        });
      for (auto& th : pool) th.join();
      direct.push_back(nowMs() - t0);
    }
    std::printf("one map's Gaussian at %.2f px: %s %.1f ms, direct %d taps %.1f ms, ratio %.2f   [%s]\n", sigma,
                sigma >= reconstruction::detail::kWideSigmaPx ? "half-resolution" : "direct (narrow)",
                bench::median(half_res), 2 * reconstruction::detail::kernelRadius(sigma) + 1, bench::median(direct),
                bench::median(direct) / bench::median(half_res), loadNow().c_str());
  }

  // With I/O: the take on disk, then reconstructTake (decode, compute, write
  // EXR/PNG, flush every file and the directories), alternated with the
  // OpenCV path it replaced; frames in the page cache (as right after a
  // capture) and, last, read from the disk (dropped from the cache first).
  fs::create_directories(fs::path(dir) / "frames/cam0");
  nlohmann::json m = {{"format", "polarig.take/1"}, {"take_id", "001-bench"}, {"leds", nlohmann::json::array()}};
  m["cameras"] = {{{"id", "cam0"}, {"width", width}, {"height", height}, {"bit_depth", 12}, {"black_level", 64},
                   {"intrinsics", {{"fx", cam.fx}, {"fy", cam.fy}, {"cx", cam.cx}, {"cy", cam.cy}}},
                   {"rotation", cam.rotation}, {"translation", cam.translation}}};
  m["shots"] = nlohmann::json::array();
  for (const auto& s : shots) {
    cv::imwrite((fs::path(dir) / s.file).string(), s.image);
    m["shots"].push_back({{"index", s.index}, {"pattern", s.pattern.name()}, {"polarization", toString(s.polarization)},
                          {"frames", {{{"camera", "cam0"}, {"file", s.file}}}}});
  }
  std::ofstream(fs::path(dir) / "take.json") << m.dump();
  ::sync();
  std::vector<IoTimes> now_t, before_t, cold_t, serial_t;
  nlohmann::json chosen;
  auto takeOnce = [&](std::vector<IoTimes>& into, bool overlap = true) -> bool {
    ReconOptions o = opt;
    o.overlap_writes = overlap;
    const double cpu0 = cpuMs();
    auto r = reconstructTake(dir, o);
    if (!r) {
      std::fprintf(stderr, "reconstructTake: %s\n", r.error().message.c_str());
      return false;
    }
    const auto& t = r.value().metrics["cameras"]["cam0"]["timing_ms"];
    into.push_back({r.value().seconds * 1000, t["load"].get<double>(), t["compute"].get<double>(),
                    t["write"].get<double>(), cpuMs() - cpu0});
    std::ifstream rj(fs::path(dir) / "recon/cam0/recon.json");
    chosen = nlohmann::json::parse(rj, nullptr, false);
    return true;
  };
  for (int i = 0; i < std::max(1, runs / 2 + 1); ++i) {
    if (baseline) {
      const double cpu0 = cpuMs();
      auto b = openCvPath(dir, cam, shots, opt);
      if (!b) {
        std::fprintf(stderr, "OpenCV path failed\n");
        return 1;
      }
      b->cpu = cpuMs() - cpu0;
      before_t.push_back(*b);
    }
    if (!takeOnce(now_t)) return 1;
    if (!takeOnce(serial_t, false)) return 1;
  }
  for (int i = 0; i < std::max(1, runs / 2 + 1); ++i) {
    dropFromCache(dir);
    if (!takeOnce(cold_t)) return 1;
  }
  std::uintmax_t out_bytes = 0;
  for (const auto& e : fs::directory_iterator(fs::path(dir) / "recon/cam0")) out_bytes += e.file_size();
  auto row = [](const char* name, const std::vector<IoTimes>& v) {
    std::vector<double> tot, load, comp, wr, cpu;
    for (const IoTimes& t : v) {
      tot.push_back(t.total);
      load.push_back(t.load);
      comp.push_back(t.compute);
      wr.push_back(t.write);
      cpu.push_back(t.cpu);
    }
    std::printf("%-52s median %5.0f ms (decode 15 PGM %4.0f, compute %4.0f, write + fsync after it %5.0f; CPU %5.0f ms)   [%s]\n",
                name, bench::median(tot), bench::median(load), bench::median(comp), bench::median(wr),
                bench::median(cpu), loadNow().c_str());
    return bench::median(tot);
  };
  const double before_ms = baseline ? row("before: OpenCV path, EXR zip", before_t) : 0;
  const double now_ms = row(("reconstructTake, EXR " + exr + ", frames cached").c_str(), now_t);
  const double serial_ms = row("  the same, files written after the compute", serial_t);
  std::printf("writing during the compute: end to end ratio after-compute / during %.2f\n", serial_ms / now_ms);
  const double cold_ms = row(("reconstructTake, EXR " + exr + ", frames from disk").c_str(), cold_t);
  if (baseline) std::printf("end to end ratio before / now: %.2f\n", before_ms / now_ms);
  std::printf("outputs %.1f MB; filters chosen %.2f / %.2f px\n", out_bytes / 1e6, chosen.at("parameters").value("diffuse_normal_sigma_px", -1.0),
              chosen.at("parameters").value("specular_normal_sigma_px", -1.0));
  fs::remove_all(dir);
  std::printf("result: compute %s (target <= 300 ms), end to end %s (target <= 1500 ms; frames from disk %s)\n",
              bench::median(wall) <= 300 ? "within target" : "OUTSIDE target",
              now_ms <= 1500 ? "within target" : "OUTSIDE target", cold_ms <= 1500 ? "within" : "outside");
  return 0;
}
