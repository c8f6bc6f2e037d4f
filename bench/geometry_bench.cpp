// Geometry speed (issue 10): the Nehab refinement of a 1 MP depth map, and a
// whole take's geometry at 2 x 12 MP (stereo, refinement, mesh, files) with
// the split between stages. The scene is the geometry tests' textured height
// field (tests/unit/geometry/synthetic_surface.h), rendered here; the maps
// (albedo, specular normals with 1 degree noise, mask) are written as
// reconstructTake would, then reconstructGeometry runs on them. Medians of
// several runs.
//
//   build/release/bin/geometry_bench [--runs N] [--refine-width W] [--take-width W] [--dir DIR] [--no-take]
#include <stdlib.h>
#include <sys/resource.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "../tests/unit/geometry/synthetic_rig.h"
#include "../tests/unit/geometry/synthetic_surface.h"
#include "bench_util.h"
#include "polarig/geometry/geometry.h"

using namespace polarig;
using namespace polarig::geotest;
using nlohmann::json;

namespace {

double nowMs() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

// CPU seconds of this process (all threads): on a shared machine the wall
// time measures the load as much as the code, so both are printed.
double cpuSeconds() {
  rusage u{};
  ::getrusage(RUSAGE_SELF, &u);
  return static_cast<double>(u.ru_utime.tv_sec + u.ru_stime.tv_sec) +
         static_cast<double>(u.ru_utime.tv_usec + u.ru_stime.tv_usec) * 1e-6;
}

// The 1-minute load average, to print beside the figures.
double loadAverage() {
  double l[1] = {0};
  return ::getloadavg(l, 1) == 1 ? l[0] : -1;
}

cv::Mat noisy(const cv::Mat& normal, double deg, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<double> g(0, deg * M_PI / 180);
  cv::Mat out = normal.clone();
  for (int y = 0; y < out.rows; ++y)
    for (int x = 0; x < out.cols; ++x) {
      cv::Vec3f& m = out.at<cv::Vec3f>(y, x);
      if (m == cv::Vec3f(0, 0, 0)) continue;
      const cv::Vec3d n = cv::normalize(cv::Vec3d(m[0], m[1], m[2]) + cv::Vec3d(g(rng), g(rng), g(rng)));
      m = cv::Vec3f(n);
    }
  return out;
}

// Two cameras 0.2 m apart at 0.55 m, focal chosen so the patch (0.2 m) fills
// the frame's height; width x 3/4 pixels.
std::pair<CameraModel, CameraModel> cameras(int width) {
  const int height = width * 3 / 4;
  const double f = height / 2.0 * 0.55 / 0.09;
  return {lookAt("cam0", width, height, f, {0.10, 0.01, 0.55}, {0, 0, 0.02}, {-0.06, 0.03, 0.0002, -0.0001, 0}),
          lookAt("cam1", width, height, f, {-0.10, 0.02, 0.55}, {0, 0, 0.02}, {-0.05, 0.02, -0.0002, 0.0002, 0})};
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"geometry speed: refinement of 1 MP, a 2 x 12 MP take's geometry"};
  int runs = 3, refine_width = 1152, take_width = 4000;
  std::string dir = "/tmp/polarig-geometry-bench";
  bool no_take = false;
  app.add_option("--runs", runs, "runs per figure (median)");
  app.add_option("--refine-width", refine_width, "refinement image width (x 3/4 high; 1152: 1.0 MP)");
  app.add_option("--take-width", take_width, "take camera width (x 3/4 high; 4000: 12 MP)");
  app.add_option("--dir", dir, "where the bench take is written");
  app.add_flag("--no-take", no_take, "only the refinement");
  CLI11_PARSE(app, argc, argv);
  setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0);
  std::printf("machine: %s\n", bench::machineLine().c_str());
  const Surface surf;
  const Texture tex;

  {  // Refinement alone: truth + noise in, so only refineDepth is timed.
    const auto [ref, other] = cameras(refine_width);
    (void)other;
    const SurfaceView v = renderSurface(ref, surf, tex, 0.1, 1);
    std::mt19937 rng(1);
    std::normal_distribution<double> g(0, 0.15e-3);
    cv::Mat depth = v.depth.clone();
    for (int y = 0; y < depth.rows; ++y)
      for (int x = 0; x < depth.cols; ++x)
        if (depth.at<float>(y, x) > 0) depth.at<float>(y, x) += static_cast<float>(g(rng));
    const cv::Mat normals = noisy(v.normal, 1.0, 2);
    // The same system solved cold (CG from the stereo depth) and with the
    // coarse-to-fine warm start, one after the other in one run (compare
    // them within a run: the machine's load changes between runs), with
    // each solution's RMS to the truth depth.
    for (const int levels : {0, geometry::RefineOptions{}.coarse_levels}) {
      std::vector<double> total, solve, build, correct, its, cpu, rms;
      json coarse;
      for (int r = 0; r < runs; ++r) {
        geometry::RefineOptions ro;
        ro.coarse_levels = levels;
        const double c0 = cpuSeconds();
        auto res = geometry::refineDepth(ref, depth, normals, ro);
        cpu.push_back(cpuSeconds() - c0);
        if (!res) {
          std::fprintf(stderr, "refine: %s\n", res.error().message.c_str());
          return 1;
        }
        const json& t = res->info["timing_ms"];
        total.push_back(t.value("total", 0.0));
        solve.push_back(t.value("solve", 0.0));
        build.push_back(t.value("build", 0.0));
        correct.push_back(t.value("normal_correction", 0.0));
        its.push_back(res->info.value("iterations", 0));
        coarse = res->info.value("coarse_iterations", json::array());
        double e2 = 0;
        std::size_t ne = 0;
        for (int y = 0; y < depth.rows; ++y)
          for (int x = 0; x < depth.cols; ++x) {
            const float z = res->depth.at<float>(y, x), t0 = v.depth.at<float>(y, x);
            if (z > 0 && t0 > 0) e2 += (z - t0) * (z - t0), ++ne;
          }
        rms.push_back(1e3 * std::sqrt(e2 / std::max<std::size_t>(1, ne)));
      }
      std::printf("refinement, %dx%d (%.2f MP, %d px valid), coarse_levels %d: median %.0f ms (target <= 1500 ms; "
                  "CPU %.2f s; load average %.1f): normal correction %.0f, build %.0f, CG solve %.0f (%.0f iterations "
                  "at full size, coarser levels %s); depth RMS to truth %.4f mm\n",
                  ref.width, ref.height, ref.width * ref.height / 1e6, cv::countNonZero(v.mask), levels,
                  bench::median(total), bench::median(cpu), loadAverage(), bench::median(correct), bench::median(build),
                  bench::median(solve), bench::median(its), coarse.dump().c_str(), bench::median(rms));
    }
  }
  if (no_take) return 0;

  // A whole take's geometry from maps on disk.
  const auto [ref, other] = cameras(take_width);
  const fs::path take = fs::path(dir) / "001-bench";
  fs::remove_all(take);
  json cams = json::array();
  const double r0 = nowMs();
  for (const CameraModel* c : {&ref, &other}) {
    const SurfaceView v = renderSurface(*c, surf, tex, 0.1, 1);
    cams.push_back(geometry::cameraToJson(*c));
    const fs::path d = take / "recon" / c->id;
    fs::create_directories(d);
    cv::imwrite((d / "albedo_diffuse.exr").string(), v.image);
    cv::imwrite((d / "normal_specular.exr").string(), noisy(v.normal, 1.0, 3));
    cv::imwrite((d / "mask.png").string(), v.mask);
  }
  std::ofstream(take / "take.json") << json{{"format", "polarig.take/1"}, {"take_id", "001-bench"},
                                             {"cameras", cams}, {"calibration", {{"id", "bench"}, {"file", "-"}}}}
                                           .dump(2);
  std::printf("take: 2 cameras %dx%d (%.1f MP) rendered and written in %.1f s\n", ref.width, ref.height,
              ref.width * ref.height / 1e6, (nowMs() - r0) / 1000);
  std::vector<double> total, load, rectify, sgbm, subpixel, tri, corr, build, solve, normals, write, cpu;
  json last;
  for (int r = 0; r < runs; ++r) {
    const double c0 = cpuSeconds();
    auto res = geometry::reconstructGeometry(take, {});
    cpu.push_back(cpuSeconds() - c0);
    if (!res) {
      std::fprintf(stderr, "geometry: %s\n", res.error().message.c_str());
      return 1;
    }
    total.push_back(res->seconds * 1000);
    const json t = res->metrics["cam0"]["timing_ms"];
    load.push_back(t.value("load", 0.0));
    rectify.push_back(t["stereo"].value("rectify", 0.0));
    sgbm.push_back(t["stereo"].value("sgbm", 0.0));
    subpixel.push_back(t["stereo"].value("subpixel", 0.0));
    tri.push_back(t["stereo"].value("triangulate", 0.0));
    corr.push_back(t["refine"].value("normal_correction", 0.0));
    build.push_back(t["refine"].value("build", 0.0));
    solve.push_back(t["refine"].value("solve", 0.0));
    normals.push_back(t["refine"].value("normals", 0.0));
    write.push_back(t.value("write", 0.0));
    last = res->metrics["cam0"];
  }
  const double other_ms = bench::median(total) - bench::median(load) - bench::median(rectify) - bench::median(sgbm) -
                          bench::median(subpixel) - bench::median(tri) - bench::median(corr) - bench::median(build) -
                          bench::median(solve) - bench::median(normals) - bench::median(write);
  std::printf("whole take's geometry: median %.2f s (target <= 20 s; CPU %.1f s; load average %.1f); coverage %.1f %%, "
              "%zu vertices, %zu faces\n",
              bench::median(total) / 1000, bench::median(cpu), loadAverage(), 100 * last.value("coverage", 0.0),
              last["mesh"].value("vertices", std::size_t{0}), last["mesh"].value("faces", std::size_t{0}));
  std::printf("  load maps %.0f ms | stereo: rectify %.0f, SGBM %.0f, subpixel %.0f, triangulate %.0f | refine: "
              "normal correction %.0f, build %.0f, CG %.0f, normals %.0f | write (EXR, PLY, PNG, fsync) %.0f | rest %.0f\n",
              bench::median(load), bench::median(rectify), bench::median(sgbm), bench::median(subpixel),
              bench::median(tri), bench::median(corr), bench::median(build), bench::median(solve),
              bench::median(normals), bench::median(write), other_ms);
  fs::remove_all(take);
  return 0;
}
