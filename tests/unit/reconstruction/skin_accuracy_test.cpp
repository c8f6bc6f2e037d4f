// The maps on skin (issue 11): the sim head with skin-scale relief (fine
// wrinkles and pores, displaced), a subsurface blur of the diffuse response,
// a varying specular albedo and Phong exponent (sim/README.md "Skin"), seen
// through both sensor presets. Takes are rendered in process with the sim's
// HeadModel, CameraView and shade() and the sim camera's sensor model, on a
// 320x240 crop of the sim rig's cam0 (0.34 mm per pixel: the wrinkles'
// 0.6-2 mm wavelengths are 1.8-6 px, a pore's sigma 0.44 px; 2 x 2 rays per
// pixel rather than the skin's default 3 x 3, to keep the ray cast short),
// swept over exposure x relief x both gradient protocols.
//
// Asserted: on every take the default (filter width chosen from the data)
// within 1.1x of the mean error of the best fixed width a sweep finds with
// the truth, diffuse against the diffuse truth (the blurred surface), specular
// against the surface's; the Phong exponent map within 20 % mean relative
// error where ks is at least its median. Detail fidelity (R^2 of the band
// below about 5 px) is printed beside it: `ctest -R SkinAccuracy -V`.
#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <map>
#include <memory>
#include <mutex>
#include <random>

#include <opencv2/imgproc.hpp>

#include "polarig/sim/scene.h"
#include "filter_scoring.h"
#include "sphere.h"

namespace polarig::recontest {
namespace {

using reconstruction::CameraMaps;
using reconstruction::ReconOptions;

struct SkinCase {
  const char* protocol;  // "15" or "8"
  double exposure;       // x the sim's default signal
  double relief;         // x the default skin relief (wrinkles and pores); 0: none
  const char* sensor = "machine-vision";
};

constexpr int kWidth = 320, kHeight = 240;

// The sim rig's cam0 (config/rig.sim.json), cropped: principal point moved.
drivers::CameraCalibration cam0Crop(int w, int h) {
  drivers::CameraCalibration c;
  c.width = w;
  c.height = h;
  c.fx = c.fy = 2900;
  c.cx = 36;  // the head's right limb inside the crop: some background for the 8-shot ambient estimate
  c.cy = (h - 1) / 2.0;
  c.rotation = {0.984807753012, 0, 0.173648177667, 0, -1, 0, 0.173648177667, 0, -0.984807753012};
  c.translation = {0, 0, 1};
  return c;
}

sim::HeadParams skinHead(double relief) {
  sim::HeadParams hp;
  hp.skin.enabled = true;
  hp.supersample = 2;
  hp.skin.wrinkle_um *= relief;
  hp.skin.pore_depth_um *= relief;
  return hp;
}

// One view per relief level, shared by the cases (the ray cast is most of a
// case's cost).
struct Head {
  sim::HeadParams params;
  std::shared_ptr<const sim::HeadModel> model;
  sim::CameraView view;
};
const Head& headFor(double relief) {
  static std::mutex mu;
  static std::map<double, std::unique_ptr<Head>> cache;
  std::lock_guard<std::mutex> g(mu);
  auto& slot = cache[relief];
  if (!slot) {
    slot = std::make_unique<Head>();
    slot->params = skinHead(relief);
    slot->model = std::make_shared<const sim::HeadModel>(slot->params);
    const auto t0 = std::chrono::steady_clock::now();
    slot->view = sim::CameraView::build(*slot->model, cam0Crop(kWidth, kHeight));
    std::printf("skin relief x%.1f: ray cast %.2f s\n", relief,
                std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  return *slot;
}

struct Rendered {
  CameraInfo cam;
  std::vector<ShotFrame> shots;
  cv::Mat truth_normal, truth_diffuse, truth_mask;  // (z, y, x); 255 on the head
  cv::Mat truth_ks, truth_exponent;                 // CV_32FC1
};

Rendered render(const SkinCase& k, unsigned seed) {
  const std::vector<ShotDef> defs = std::string(k.protocol) == "15" ? protocol15() : protocol8();
  const Head& head = headFor(k.relief);
  const sim::CameraView& view = head.view;
  sim::SensorParams sensor;
  EXPECT_TRUE(sim::sensorPreset(k.sensor, sensor)) << k.sensor;
  const drivers::CameraCalibration cal = cam0Crop(kWidth, kHeight);
  Rendered r;
  CameraInfo& cam = r.cam;
  cam.id = "cam0";
  cam.width = cal.width;
  cam.height = cal.height;
  cam.bit_depth = sensor.bit_depth;
  cam.black_level = sensor.black_level;
  cam.fx = cal.fx;
  cam.fy = cal.fy;
  cam.cx = cal.cx;
  cam.cy = cal.cy;
  cam.rotation = cal.rotation;
  cam.translation = cal.translation;
  r.truth_normal = cv::Mat(cal.height, cal.width, CV_32FC3, cv::Scalar::all(0));
  r.truth_diffuse = cv::Mat(cal.height, cal.width, CV_32FC3, cv::Scalar::all(0));
  r.truth_mask = cv::Mat(cal.height, cal.width, CV_8UC1, cv::Scalar::all(0));
  r.truth_ks = cv::Mat(cal.height, cal.width, CV_32FC1, cv::Scalar::all(0));
  r.truth_exponent = cv::Mat(cal.height, cal.width, CV_32FC1, cv::Scalar::all(0));
  for (std::size_t i = 0; i < view.size(); ++i) {
    const int p = static_cast<int>(view.pixel[i]);
    r.truth_normal.at<cv::Vec3f>(p) = {view.nz[i], view.ny[i], view.nx[i]};
    r.truth_diffuse.at<cv::Vec3f>(p) = {view.dnz[i], view.dny[i], view.dnx[i]};
    r.truth_mask.at<std::uint8_t>(p) = 255;
    r.truth_ks.at<float>(p) = view.specular[i];
    r.truth_exponent.at<float>(p) = view.exponent[i];
  }
  // The sim camera's sensor (sim/README.md "Sensor"): scale 1.2 (2^bits - 1 -
  // black) DN per unit radiance x exposure, ambient 0.01, photon and read noise.
  const double full = (1 << sensor.bit_depth) - 1;
  const double g = 1.2 * (full - sensor.black_level) * k.exposure, ambient = 0.01;
  std::mt19937 rng(seed);
  std::normal_distribution<double> unit(0, 1);
  for (std::size_t s = 0; s < defs.size(); ++s) {
    const Pattern pat = parsePattern(defs[s].pattern, 0).value();
    const bool parallel = defs[s].polarization == "parallel";
    const sim::Shading sh = sim::shade(view, pat, {}, *head.model);
    cv::Mat radiance(cal.height, cal.width, CV_64FC1, cv::Scalar(ambient));
    for (std::size_t i = 0; i < view.size(); ++i)
      radiance.at<double>(static_cast<int>(view.pixel[i])) += sh.diffuse[i] / 2 + (parallel ? sh.specular[i] : 0.0);
    cv::Mat img(cal.height, cal.width, CV_16UC1);
    for (int p = 0; p < img.rows * img.cols; ++p) {
      const double v = g * radiance.at<double>(p);
      const double noisy = v + std::sqrt(v / sensor.electrons_per_dn + sensor.read_noise_dn * sensor.read_noise_dn) *
                                   unit(rng) + sensor.black_level;
      img.at<std::uint16_t>(p) = static_cast<std::uint16_t>(std::clamp(std::round(noisy), 0.0, full));
    }
    ShotFrame f;
    f.index = static_cast<int>(s);
    f.pattern = pat;
    f.polarization = parallel ? Polarization::Parallel : Polarization::Cross;
    f.image = img;
    f.file = "frames/cam0/" + ShotSpec{f.pattern, f.polarization}.fileStem(f.index) + ".pgm";
    r.shots.push_back(std::move(f));
  }
  return r;
}

// Detail fidelity: R^2 of the map's high-pass band (the map minus its
// Gaussian of sigma 1 px, whose response is 1/2 at about 5 px wavelength)
// against the truth's, over pixels 4 px inside both masks. 1: every fine
// detail of the truth is there; 0: none (or as much noise as detail);
// negative: more invented than real.
double detailR2(const cv::Mat& est, const cv::Mat& truth, const cv::Mat& mask_a, const cv::Mat& mask_b) {
  cv::Mat both = mask_a & mask_b, inner, be, bt;
  cv::erode(both, inner, cv::getStructuringElement(cv::MORPH_RECT, cv::Size(9, 9)));
  cv::GaussianBlur(est, be, cv::Size(7, 7), 1.0);
  cv::GaussianBlur(truth, bt, cv::Size(7, 7), 1.0);
  be = est - be;
  bt = truth - bt;
  double res = 0, tot = 0;
  cv::Vec3d mean(0, 0, 0);
  std::size_t n = 0;
  for (int p = 0; p < est.rows * est.cols; ++p)
    if (inner.at<std::uint8_t>(p)) {
      mean += cv::Vec3d(bt.at<cv::Vec3f>(p));
      ++n;
    }
  if (n == 0) return 0;
  mean /= static_cast<double>(n);
  for (int p = 0; p < est.rows * est.cols; ++p)
    if (inner.at<std::uint8_t>(p)) {
      const cv::Vec3d e(be.at<cv::Vec3f>(p)), t(bt.at<cv::Vec3f>(p));
      res += (e - t).dot(e - t);
      tot += (t - mean).dot(t - mean);
    }
  return tot > 0 ? 1 - res / tot : 0;
}

using Errors = MapErrors;

Errors errors(const Rendered& r, const ReconOptions& opt, CameraMaps& maps) {
  const auto st = reconstruction::reconstructCameraInto(r.cam, r.shots, {}, opt, maps);
  EXPECT_TRUE(st.ok()) << st.error().message;
  return {angularError(maps.normal_diffuse, r.truth_diffuse, maps.mask, r.truth_mask).mean_deg,
          angularError(maps.normal_specular, r.truth_normal, maps.mask, r.truth_mask).mean_deg,
          detailR2(maps.normal_diffuse, r.truth_diffuse, maps.mask, r.truth_mask),
          detailR2(maps.normal_specular, r.truth_normal, maps.mask, r.truth_mask)};
}

std::string caseName(const SkinCase& k) {
  char name[96];
  std::snprintf(name, sizeof name, "p%s_exp%03d_relief%03d%s", k.protocol, static_cast<int>(k.exposure * 100),
                static_cast<int>(k.relief * 100), std::string(k.sensor) == "stills-14bit" ? "_stills14" : "");
  return name;
}

class SkinAccuracy : public ::testing::TestWithParam<SkinCase> {};

TEST_P(SkinAccuracy, DefaultWithinATenthOfTheBestFixedWidth) {
  const SkinCase k = GetParam();
  const Rendered r = render(k, 11);
  ReconOptions opt;
  CameraMaps maps;
  const Errors def = errors(r, opt, maps);
  const double take_filter_ms = maps.info["timing"]["normal_filter_ms"].get<double>();
  const double chosen_d = maps.info["parameters"]["diffuse_normal_sigma_px"].get<double>();
  const double chosen_s = maps.info["parameters"]["specular_normal_sigma_px"].get<double>();
  const json filters = maps.info["parameters"]["normal_filters"];  // a copy: the sweep reuses maps
  EXPECT_EQ(filters["diffuse"]["method"], "sure");
  EXPECT_EQ(filters["specular"]["method"], "sure");
  // A width per region (ReconOptions::per_region_filter) on the same take.
  ReconOptions regional = opt;
  regional.per_region_filter = true;
  const Errors reg = errors(r, regional, maps);
  const json reg_filters = maps.info["parameters"]["normal_filters"];
  const double region_filter_ms = maps.info["timing"]["normal_filter_ms"].get<double>();
  for (const char* m : {"diffuse", "specular"}) {
    ASSERT_TRUE(reg_filters[m].contains("regions")) << m;
    EXPECT_EQ(reg_filters[m]["sigma_px"], filters[m]["sigma_px"]) << m << ": the take's width is the same";
  }
  auto regionSummary = [&](const char* m) {
    const json& g = reg_filters[m]["regions"];
    char buf[160];
    std::snprintf(buf, sizeof buf, "%.2f/%.2f/%.2f px, %d of %d tiles own", g["min_sigma_px"].get<double>(),
                  g["median_sigma_px"].get<double>(), g["max_sigma_px"].get<double>(),
                  g["own_estimate"].get<int>(), g["tiles"].get<int>());
    return std::string(buf);
  };
  std::printf("  %s per region / per take: diffuse %.3f / %.3f deg (%+.1f %%, R2 %.3f / %.3f; %s), specular "
              "%.3f / %.3f deg (%+.1f %%, R2 %.3f / %.3f; %s); normal filters %.1f / %.1f ms\n",
              caseName(k).c_str(), reg.diffuse, def.diffuse, 100 * (reg.diffuse / def.diffuse - 1), reg.diffuse_r2,
              def.diffuse_r2, regionSummary("diffuse").c_str(), reg.specular, def.specular,
              100 * (reg.specular / def.specular - 1), reg.specular_r2, def.specular_r2,
              regionSummary("specular").c_str(), region_filter_ms, take_filter_ms);
  if (std::getenv("POLARIG_FILTER_DUMP")) std::printf("%s\n", reg_filters.dump().c_str());
  // The sweep with the truth: 0, 0.4-0.6 px in 0.1 px (0.25 px is no filter
  // at all: its neighbour taps are 3e-4), 0.75-3 px in 0.25, then 3.5, 4, 5, 6.
  // Per region: every 32 px tile (11 mm) at its own best width of the sweep.
  RegionOracle region_d(32), region_s(32);
  const BestWidth best = bestFixedWidth(
      {0.0, 0.4, 0.5, 0.6, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5, 2.75, 3.0, 3.5, 4.0, 5.0, 6.0},
      [&](const ReconOptions& fixed) { return errors(r, fixed, maps); },
      [&](double w, const Errors& e) {
        region_d.add(maps.normal_diffuse, r.truth_diffuse, maps.mask, r.truth_mask);
        region_s.add(maps.normal_specular, r.truth_normal, maps.mask, r.truth_mask);
        if (std::getenv("POLARIG_FILTER_DUMP"))
          std::printf("  fixed %.2f px: diffuse %.3f, specular %.3f deg (rms %.3f)\n", w, e.diffuse, e.specular,
                      angularError(maps.normal_specular, r.truth_normal, maps.mask, r.truth_mask).rms_deg);
      });
  const double best_d = best.diffuse, best_s = best.specular, at_d = best.at_diffuse, at_s = best.at_specular,
               best_r2_d = best.diffuse_r2, best_r2_s = best.specular_r2;
  std::printf("| %s | %s | %.2f | %.1f | %.3f (%.2f px) / %.3f (%.2f) = %.3f | %.3f (%.2f px) / %.3f (%.2f) = %.3f | "
              "%.2f / %.2f | %.2f / %.2f |\n",
              k.sensor, k.protocol, k.exposure, k.relief, def.diffuse, chosen_d, best_d, at_d, def.diffuse / best_d,
              def.specular, chosen_s, best_s, at_s, def.specular / best_s, def.diffuse_r2, best_r2_d, def.specular_r2,
              best_r2_s);
  std::printf("  %s per region (32 px tiles, each at its best width, chosen with the truth): diffuse %.3f deg "
              "(%.1f %% below the best single width), specular %.3f deg (%.1f %% below)\n",
              caseName(k).c_str(), region_d.mean(), 100 * (1 - region_d.mean() / best_d), region_s.mean(),
              100 * (1 - region_s.mean() / best_s));
  if (std::getenv("POLARIG_FILTER_DUMP")) std::printf("%s\n", filters.dump().c_str());
  EXPECT_LE(def.diffuse, 1.1 * best_d) << "diffuse: chosen " << chosen_d << " px, best " << at_d << " px";
  EXPECT_LE(def.specular, 1.1 * best_s) << "specular: chosen " << chosen_s << " px, best " << at_s << " px";
}

INSTANTIATE_TEST_SUITE_P(
    ExposureReliefProtocol, SkinAccuracy,
    ::testing::Values(SkinCase{"15", 1.0, 1}, SkinCase{"15", 0.5, 1}, SkinCase{"15", 0.25, 1},
                      SkinCase{"15", 1.0, 0}, SkinCase{"15", 0.25, 0}, SkinCase{"15", 1.0, 2.5},
                      SkinCase{"15", 0.25, 2.5}, SkinCase{"8", 1.0, 1}, SkinCase{"8", 0.5, 1},
                      SkinCase{"8", 0.25, 1}, SkinCase{"8", 1.0, 0}, SkinCase{"8", 1.0, 2.5},
                      SkinCase{"8", 0.25, 2.5}, SkinCase{"15", 1.0, 1, "stills-14bit"},
                      SkinCase{"15", 0.25, 2.5, "stills-14bit"}, SkinCase{"8", 1.0, 1, "stills-14bit"}),
    [](const ::testing::TestParamInfo<SkinCase>& i) { return caseName(i.param); });

// The Phong exponent map against the exponent the skin was rendered with
// (15-80, varying over 8-40 mm): mean relative error <= 20 % where ks is at
// least its median, and most of those pixels estimated.
class SkinExponent : public ::testing::TestWithParam<SkinCase> {};

TEST_P(SkinExponent, WithinAFifthWhereTheSpecularSignalIsStrong) {
  const SkinCase k = GetParam();
  const Rendered r = render(k, 5);
  ReconOptions opt;
  CameraMaps maps;
  ASSERT_TRUE(reconstruction::reconstructCameraInto(r.cam, r.shots, {}, opt, maps).ok());
  ASSERT_FALSE(maps.specular_exponent.empty());
  const ExponentError e =
      exponentErrorWhereStrong(maps.specular_exponent, maps.mask, r.truth_exponent, r.truth_ks, r.truth_mask);
  ASSERT_GT(e.strong, 0u);
  const double rel = e.mean_relative, lo = e.truth_min, hi = e.truth_max;
  const std::size_t n = e.estimated, strong = e.strong;
  const float median_ks = e.median_ks;
  std::printf("| %s | %s | %.2f | %.1f | exponent %.0f-%.0f | %.1f %% | %.0f %% of %zu px with ks >= %.3f |\n",
              k.sensor, k.protocol, k.exposure, k.relief, lo, hi, 100 * rel,
              100.0 * static_cast<double>(n) / static_cast<double>(strong), strong, median_ks);
  EXPECT_LE(rel, 0.20);
  EXPECT_GE(n, strong / 2) << "too few pixels estimated";
}

INSTANTIATE_TEST_SUITE_P(ProtocolAndSensor, SkinExponent,
                         ::testing::Values(SkinCase{"15", 1.0, 1}, SkinCase{"8", 1.0, 1},
                                           SkinCase{"15", 1.0, 1, "stills-14bit"},
                                           SkinCase{"8", 1.0, 1, "stills-14bit"}),
                         [](const ::testing::TestParamInfo<SkinCase>& i) { return caseName(i.param); });

}  // namespace
}  // namespace polarig::recontest
