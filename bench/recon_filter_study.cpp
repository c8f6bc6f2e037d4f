// Accuracy study, not a speed benchmark: how low can a linear filter of the
// specular reflection vectors bring the mean specular normal error of a
// simulated take (one with truth/<camera>/)? The library filters the
// reflection-vector numerators with a Gaussian (docs/reconstruction.md
// "Denoising"); this sweeps other kernel shapes on the same numerators, so a
// claim like "no linear filter gets polarized-gradient-8 under 1 degree"
// rests on a measurement instead of on one kernel family.
//
// The numerators are formed here from the frames exactly as the library's
// plan does for the shipped protocols (complement difference S_a+ - S_a- when
// both exist, else 2 S_a+ - S_full, S = parallel - cross; offsets cancel in
// every difference), zeroed outside the library's own valid mask, filtered in
// the frequency domain (cv::dft; the head lies inside the frame, so the
// periodic border does not matter), then normalised and turned into half
// vectors with the per-pixel view direction, and scored against the truth
// normals over truth mask ∩ valid mask like tests/unit/reconstruction.
//
// Not included: an oracle Wiener filter built from a noise-free capture. On
// the numerators its mean-square optimum keeps the specular albedo's texture
// and the mask edge (signal power at high frequency that says nothing about
// direction) and scored 1.94 degrees on the 8-shot take, worse than any
// Gaussian, so it bounds nothing.
//
//   build/release/bin/recon_filter_study TAKE_DIR [--camera cam0]
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "polarig/reconstruction/reconstruct.h"

using namespace polarig;
using namespace polarig::reconstruction;
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

[[noreturn]] void fail(const std::string& msg) {
  std::fprintf(stderr, "recon_filter_study: %s\n", msg.c_str());
  std::exit(2);
}

cv::Mat readImage(const fs::path& p) {
  setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0);
  cv::Mat m = cv::imread(p.string(), cv::IMREAD_UNCHANGED);
  if (m.empty()) fail("cannot read " + p.string());
  return m;
}

struct Take {
  CameraInfo cam;
  std::vector<ShotFrame> shots;
  std::vector<Vec3> leds;
};

Take loadTake(const fs::path& dir, const std::string& camera_id) {
  std::ifstream in(dir / "take.json");
  if (!in) fail("no take.json in " + dir.string());
  const json t = json::parse(in);
  Take take;
  for (const auto& l : t.at("leds")) take.leds.push_back({l.at(0), l.at(1), l.at(2)});
  bool found = false;
  for (const auto& c : t.at("cameras")) {
    if (c.at("id") != camera_id) continue;
    CameraInfo& ci = take.cam;
    ci.id = camera_id;
    ci.width = c.at("width");
    ci.height = c.at("height");
    ci.bit_depth = c.at("bit_depth");
    ci.black_level = c.at("black_level");
    const json& k = c.at("intrinsics");
    ci.fx = k.at("fx");
    ci.fy = k.at("fy");
    ci.cx = k.at("cx");
    ci.cy = k.at("cy");
    for (std::size_t i = 0; i < 9; ++i) ci.rotation[i] = c.at("rotation")[i];
    for (std::size_t i = 0; i < 3; ++i) ci.translation[i] = c.at("translation")[i];
    found = true;
  }
  if (!found) fail("take has no camera " + camera_id);
  for (const auto& s : t.at("shots")) {
    ShotFrame f;
    f.index = s.at("index");
    auto p = parsePattern(s.at("pattern").get<std::string>(), static_cast<int>(take.leds.size()));
    if (!p) fail("shot " + std::to_string(f.index) + ": " + p.error().message);
    f.pattern = p.value();
    f.polarization = s.at("polarization") == "parallel" ? Polarization::Parallel : Polarization::Cross;
    for (const auto& fr : s.at("frames"))
      if (fr.at("camera") == camera_id) f.file = fr.at("file");
    if (f.file.empty()) fail("shot " + std::to_string(f.index) + " has no frame of " + camera_id);
    f.image = readImage(dir / f.file);
    take.shots.push_back(std::move(f));
  }
  return take;
}

// The reflection-vector numerators (3 CV_32F planes: x, y, z) as the plan makes them.
std::vector<cv::Mat> numerators(const Take& take, std::string& method) {
  std::map<std::string, cv::Mat> img;  // "xp_cross" -> float image
  for (const ShotFrame& s : take.shots) {
    cv::Mat f;
    s.image.convertTo(f, CV_32F);
    img[s.pattern.fileToken() + "_" + toString(s.polarization)] = f;  // "xp_cross"
  }
  auto S = [&](const std::string& pat) -> cv::Mat {
    auto p = img.find(pat + "_parallel"), c = img.find(pat + "_cross");
    if (p == img.end() || c == img.end()) return {};
    return p->second - c->second;
  };
  const cv::Mat s_full = S("full");
  std::vector<cv::Mat> num;
  for (const char* axis : {"x", "y", "z"}) {
    const cv::Mat plus = S(std::string(axis) + "p"), minus = S(std::string(axis) + "m");
    if (!plus.empty() && !minus.empty()) {
      num.push_back(plus - minus);
      method += std::string(axis) + ": complement difference; ";
    } else if (!plus.empty() && !s_full.empty()) {
      num.push_back(2 * plus - s_full);
      method += std::string(axis) + ": 2 S_a+ - S_full; ";
    } else {
      fail(std::string("no ") + axis + " gradient with its complement or a full-on shot under both states");
    }
  }
  return num;
}

struct Scorer {
  const CameraInfo& cam;
  cv::Mat truth;  // CV_32FC3 (z, y, x)
  cv::Mat valid;  // CV_8U, truth mask ∩ library mask

  // Mean angular error over the valid pixels of `estimate(x, y)`, a normal in
  // the maps' (z, y, x) order; a zero vector is skipped.
  template <typename Estimate>
  double meanError(Estimate estimate) const {
    double sum = 0;
    std::size_t n = 0;
    for (int y = 0; y < valid.rows; ++y)
      for (int x = 0; x < valid.cols; ++x) {
        if (!valid.at<std::uint8_t>(y, x)) continue;
        const cv::Vec3d e = estimate(x, y), t = truth.at<cv::Vec3f>(y, x);
        const double el = cv::norm(e), tl = cv::norm(t);
        if (el <= 0 || tl <= 0) continue;
        sum += std::acos(std::clamp(e.dot(t) / (el * tl), -1.0, 1.0)) * 180 / M_PI;
        ++n;
      }
    return n ? sum / static_cast<double>(n) : NAN;
  }

  // Half vectors made from filtered reflection vectors (planes x, y, z).
  double operator()(const std::vector<cv::Mat>& r) const {
    return meanError([&](int x, int y) {
      const double u = (x - cam.cx) / cam.fx, w = (y - cam.cy) / cam.fy;
      double ray[3];
      for (int i = 0; i < 3; ++i)  // R^T (u, w, 1): rig frame
        ray[i] = cam.rotation[static_cast<std::size_t>(0 * 3 + i)] * u +
                 cam.rotation[static_cast<std::size_t>(1 * 3 + i)] * w + cam.rotation[static_cast<std::size_t>(2 * 3 + i)];
      const double rl = std::sqrt(ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]);
      const double v[3] = {r[0].at<float>(y, x), r[1].at<float>(y, x), r[2].at<float>(y, x)};
      const double vl = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      if (vl <= 0) return cv::Vec3d(0, 0, 0);
      return cv::Vec3d(v[2] / vl - ray[2] / rl, v[1] / vl - ray[1] / rl, v[0] / vl - ray[0] / rl);
    });
  }
};

// Filters each plane with the isotropic frequency response h(|f|), f in cycles per pixel.
std::vector<cv::Mat> filtered(const std::vector<cv::Mat>& spectra, const std::function<double(double)>& h) {
  std::vector<cv::Mat> out(spectra.size());
  const int rows = spectra[0].rows, cols = spectra[0].cols;
  cv::Mat response(rows, cols, CV_32FC2);
  for (int y = 0; y < rows; ++y)
    for (int x = 0; x < cols; ++x) {
      const double fy = (y <= rows / 2 ? y : y - rows) / static_cast<double>(rows);
      const double fx = (x <= cols / 2 ? x : x - cols) / static_cast<double>(cols);
      const float g = static_cast<float>(h(std::sqrt(fx * fx + fy * fy)));
      response.at<cv::Vec2f>(y, x) = {g, 0.0f};
    }
  for (std::size_t k = 0; k < spectra.size(); ++k) {
    cv::Mat prod;
    cv::mulSpectrums(spectra[k], response, prod, 0);
    cv::dft(prod, out[k], cv::DFT_INVERSE | cv::DFT_SCALE | cv::DFT_REAL_OUTPUT);
  }
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"Specular normal error of linear filters of several shapes on one simulated take"};
  std::string take_dir, camera = "cam0";
  app.add_option("take", take_dir, "take directory with truth/<camera>/")->required();
  app.add_option("--camera", camera, "camera id");
  CLI11_PARSE(app, argc, argv);
  const fs::path dir(take_dir);

  Take take = loadTake(dir, camera);
  std::string method;
  std::vector<cv::Mat> num = numerators(take, method);

  // The library's own mask, and its own Gaussian for comparison.
  ReconOptions opt;
  opt.specular_normal_sigma_px = 0;
  auto unfiltered = reconstructCamera(take.cam, take.shots, take.leds, opt);
  if (!unfiltered) fail(unfiltered.error().message);
  const fs::path td = dir / "truth" / camera;
  Scorer score{take.cam, readImage(td / "normal.exr"), cv::Mat()};
  cv::bitwise_and(readImage(td / "mask.png"), unfiltered.value().mask, score.valid);
  for (cv::Mat& plane : num) plane.setTo(0, unfiltered.value().mask == 0);

  std::printf("take %s, camera %s, %d valid px scored; numerators: %s\n", dir.string().c_str(), camera.c_str(),
              cv::countNonZero(score.valid), method.c_str());
  auto libraryError = [&](double sigma) {
    ReconOptions o;
    o.specular_normal_sigma_px = sigma;
    auto maps = reconstructCamera(take.cam, take.shots, take.leds, o);
    if (!maps) fail(maps.error().message);
    const cv::Mat& normals = maps.value().normal_specular;
    return score.meanError([&](int x, int y) { return cv::Vec3d(normals.at<cv::Vec3f>(y, x)); });
  };

  std::vector<cv::Mat> spectra(3);
  for (int k = 0; k < 3; ++k) cv::dft(num[static_cast<std::size_t>(k)], spectra[static_cast<std::size_t>(k)], cv::DFT_COMPLEX_OUTPUT);
  std::printf("%-34s %s\n", "filter", "mean specular error (deg)");
  std::printf("%-34s %.3f\n", "none", score(num));
  struct Best {
    double err = 1e9;
    std::string name;
  };
  std::map<std::string, Best> best;
  auto run = [&](const std::string& family, const std::string& name, const std::function<double(double)>& h) {
    const double e = score(filtered(spectra, h));
    std::printf("%-34s %.3f\n", name.c_str(), e);
    if (e < best[family].err) best[family] = {e, name};
  };
  char name[96];
  for (double s : {1.0, 1.5, 2.0, 2.5, 3.0}) {
    std::snprintf(name, sizeof name, "gaussian sigma %.1f px", s);
    run("gaussian", name, [s](double f) { return std::exp(-2 * M_PI * M_PI * s * s * f * f); });
  }
  // Twicing (Tukey): 2G - G*G, a flatter pass band for the same width.
  for (double s : {2.0, 2.5, 3.0, 3.5}) {
    std::snprintf(name, sizeof name, "twiced gaussian sigma %.1f px", s);
    run("twiced gaussian", name, [s](double f) {
      const double g = std::exp(-2 * M_PI * M_PI * s * s * f * f);
      return 2 * g - g * g;
    });
  }
  // Butterworth 1 / (1 + (f / f0)^p): from Gaussian-like (p 2) to a sharp cut (p 8).
  for (double p : {2.0, 4.0, 8.0})
    for (double f0 : {0.05, 0.065, 0.08, 0.1, 0.12}) {
      std::snprintf(name, sizeof name, "butterworth order %.0f cut %.3f/px", p, f0);
      run("butterworth", name, [p, f0](double f) { return 1.0 / (1.0 + std::pow(f / f0, p)); });
    }
  std::printf("\nbest of each family:\n");
  for (const auto& [family, b] : best) std::printf("  %-18s %.3f  (%s)\n", family.c_str(), b.err, b.name.c_str());
  std::printf("library (spatial Gaussian, the same numerators): sigma 1.5 px %.3f, 2.0 px %.3f\n", libraryError(1.5),
              libraryError(2.0));
  return 0;
}
