// The normal filter's width chosen from the data (issue 11): on every take,
// the default output (width estimated per take, no truth) must come within
// 1.1x of the mean error of the best fixed width a sweep finds with the truth.
// Takes are rendered here with the sim's own head and shading (polarig_sim's
// HeadModel, CameraView, shade) and the sim's sensor model (photon noise at
// electrons_per_dn, read noise, black level, 12 bit), on a 384x288 crop of the
// sim rig's cam0 (0.34 mm per pixel; about 17 % background, which the 8-shot
// take's ambient estimate needs), swept over exposure x relief x both gradient
// protocols. Each case prints its figures (ctest -R AdaptiveFilter -V).
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdio>
#include <random>

#include <opencv2/imgproc.hpp>

#include "polarig/sim/scene.h"
#include "filter_scoring.h"
#include "sphere.h"

namespace polarig::recontest {
namespace {

using reconstruction::CameraMaps;
using reconstruction::ReconOptions;

struct Case {
  const char* protocol;  // "15" or "8"
  double exposure;       // x the sim's default signal
  double bump_deg;       // RMS tilt of the head's relief
  double exponent = 40;  // Phong m
};

struct Rendered {
  CameraInfo cam;
  std::vector<ShotFrame> shots;
  cv::Mat truth_normal, truth_mask;  // (z, y, x); 255 on the head
  cv::Mat truth_ks;                  // specular albedo, CV_32FC1
};

// The sim rig's cam0 (config/rig.sim.json), cropped: principal point moved.
drivers::CameraCalibration cam0Crop(int w, int h) {
  drivers::CameraCalibration c;
  c.width = w;
  c.height = h;
  c.fx = c.fy = 2900;
  c.cx = 100;  // the crop's left edge 100 px left of the optical axis: the head's right edge is inside
  c.cy = (h - 1) / 2.0;
  c.rotation = {0.984807753012, 0, 0.173648177667, 0, -1, 0, 0.173648177667, 0, -0.984807753012};
  c.translation = {0, 0, 1};
  return c;
}

Rendered render(const Case& k, unsigned seed) {
  const std::vector<ShotDef> defs = std::string(k.protocol) == "15" ? protocol15() : protocol8();
  sim::HeadParams hp;
  hp.bump_deg = k.bump_deg;
  hp.specular_exponent = k.exponent;
  const sim::HeadModel head(hp);
  const drivers::CameraCalibration cal = cam0Crop(384, 288);
  const sim::CameraView view = sim::CameraView::build(head, cal);
  Rendered r;
  CameraInfo& cam = r.cam;
  cam.id = "cam0";
  cam.width = cal.width;
  cam.height = cal.height;
  cam.bit_depth = 12;
  cam.black_level = 64;
  cam.fx = cal.fx;
  cam.fy = cal.fy;
  cam.cx = cal.cx;
  cam.cy = cal.cy;
  cam.rotation = cal.rotation;
  cam.translation = cal.translation;
  r.truth_normal = cv::Mat(cal.height, cal.width, CV_32FC3, cv::Scalar::all(0));
  r.truth_mask = cv::Mat(cal.height, cal.width, CV_8UC1, cv::Scalar::all(0));
  r.truth_ks = cv::Mat(cal.height, cal.width, CV_32FC1, cv::Scalar::all(0));
  for (std::size_t i = 0; i < view.size(); ++i) {
    const int y = static_cast<int>(view.pixel[i]) / cal.width, x = static_cast<int>(view.pixel[i]) % cal.width;
    r.truth_normal.at<cv::Vec3f>(y, x) = {view.nz[i], view.ny[i], view.nx[i]};
    r.truth_mask.at<std::uint8_t>(y, x) = 255;
    r.truth_ks.at<float>(y, x) = view.specular[i];
  }
  // The sim's sensor (sim/README.md "Sensor"): scale 1.2 (4095 - 64) DN per
  // unit radiance x exposure, ambient 0.01, 4 e-/DN, 2 DN read noise.
  const double g = 1.2 * (4095 - 64) * k.exposure, ambient = 0.01;
  std::mt19937 rng(seed);
  std::normal_distribution<double> unit(0, 1);
  for (std::size_t s = 0; s < defs.size(); ++s) {
    const Pattern pat = parsePattern(defs[s].pattern, 0).value();
    const bool parallel = defs[s].polarization == "parallel";
    const sim::Shading sh = sim::shade(view, pat, {}, hp);
    cv::Mat radiance(cal.height, cal.width, CV_64FC1, cv::Scalar(ambient));  // stray light, the dark shot too
    for (std::size_t i = 0; i < view.size(); ++i)
      radiance.at<double>(static_cast<int>(view.pixel[i])) += sh.diffuse[i] / 2 + (parallel ? sh.specular[i] : 0.0);
    cv::Mat img(cal.height, cal.width, CV_16UC1);
    for (int p = 0; p < img.rows * img.cols; ++p) {
      const double v = g * radiance.at<double>(p);
      const double noisy = v + std::sqrt(v / 4 + 4) * unit(rng) + cam.black_level;
      img.at<std::uint16_t>(p) = static_cast<std::uint16_t>(std::clamp(std::round(noisy), 0.0, 4095.0));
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

using Errors = MapErrors;  // detail fidelity: see detailR2

// Detail fidelity: R^2 of the map's high-pass band (wavelengths below about
// 5 px: the map minus its Gaussian of sigma 1 px, whose response is 1/2 at
// 5 px) against the truth's, over pixels 4 px inside both masks. 1: every
// fine detail of the truth is there; 0: none of it (or as much noise as
// detail); negative: more invented than real detail.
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
  for (int y = 0; y < est.rows; ++y)
    for (int x = 0; x < est.cols; ++x)
      if (inner.at<std::uint8_t>(y, x)) {
        mean += cv::Vec3d(bt.at<cv::Vec3f>(y, x));
        ++n;
      }
  if (n == 0) return 0;
  mean /= static_cast<double>(n);
  for (int y = 0; y < est.rows; ++y)
    for (int x = 0; x < est.cols; ++x)
      if (inner.at<std::uint8_t>(y, x)) {
        const cv::Vec3d e(be.at<cv::Vec3f>(y, x)), t(bt.at<cv::Vec3f>(y, x));
        res += (e - t).dot(e - t);
        tot += (t - mean).dot(t - mean);
      }
  return tot > 0 ? 1 - res / tot : 0;
}

Errors errors(const Rendered& r, const ReconOptions& opt, CameraMaps& maps) {
  const auto st = reconstruction::reconstructCameraInto(r.cam, r.shots, {}, opt, maps);
  EXPECT_TRUE(st.ok()) << st.error().message;
  return {angularError(maps.normal_diffuse, r.truth_normal, maps.mask, r.truth_mask).mean_deg,
          angularError(maps.normal_specular, r.truth_normal, maps.mask, r.truth_mask).mean_deg,
          detailR2(maps.normal_diffuse, r.truth_normal, maps.mask, r.truth_mask),
          detailR2(maps.normal_specular, r.truth_normal, maps.mask, r.truth_mask)};
}

class AdaptiveFilter : public ::testing::TestWithParam<Case> {};

TEST_P(AdaptiveFilter, DefaultWithinATenthOfTheBestFixedWidth) {
  const Case k = GetParam();
  const Rendered r = render(k, 11);
  ReconOptions opt;
  CameraMaps maps;
  const Errors def = errors(r, opt, maps);
  const double chosen_d = maps.info["parameters"]["diffuse_normal_sigma_px"].get<double>();
  const double chosen_s = maps.info["parameters"]["specular_normal_sigma_px"].get<double>();
  const json filters = maps.info["parameters"]["normal_filters"];  // a copy: the sweep reuses maps
  EXPECT_EQ(filters["diffuse"]["method"], "sure");
  EXPECT_EQ(filters["specular"]["method"], "sure");
  // The sweep with the truth, 0-4 px in 0.25 px steps, then to 6 px in 0.5.
  std::vector<double> widths;
  for (double w = 0; w <= 6.0 + 1e-9; w += w < 4 ? 0.25 : 0.5) widths.push_back(w);
  const BestWidth best = bestFixedWidth(widths, [&](const ReconOptions& fixed) { return errors(r, fixed, maps); });
  const double best_d = best.diffuse, best_s = best.specular, at_d = best.at_diffuse, at_s = best.at_specular,
               best_r2_s = best.specular_r2;
  std::printf("%s-shot exposure %.2f relief %.1f deg: diffuse %.3f deg at %.2f px (best %.3f at %.2f, ratio %.3f, "
              "estimated rms %.2f), specular %.3f deg at %.2f px (best %.3f at %.2f, ratio %.3f); "
              "detail R2 specular %.2f (best width %.2f)\n",
              k.protocol, k.exposure, k.bump_deg, def.diffuse, chosen_d, best_d, at_d, def.diffuse / best_d,
              filters["diffuse"]["estimated_rms_deg"].get<double>(), def.specular, chosen_s, best_s, at_s,
              def.specular / best_s, def.specular_r2, best_r2_s);
  if (std::getenv("POLARIG_FILTER_DUMP")) std::printf("%s\n", filters.dump().c_str());
  EXPECT_LE(def.diffuse, 1.1 * best_d) << "diffuse: chosen " << chosen_d << " px, best " << at_d << " px";
  EXPECT_LE(def.specular, 1.1 * best_s) << "specular: chosen " << chosen_s << " px, best " << at_s << " px";
}

// A width per region (ReconOptions::per_region_filter) on a take whose left
// half is 4x dimmer than its right (two renders, each pixel's noise that of
// its own exposure, spliced at a column): the tiles must choose different
// widths, the maps are blended between them without a seam at the tiles'
// borders, and the take's width and the error stay those of the per-take
// filter or better.
void perRegionSplice(const Case& bright, const Case& darker, bool both_wide) {
  Rendered r = render(bright, 11);
  const Rendered dim = render(darker, 12);
  const int split = r.cam.width / 2;
  for (std::size_t s = 0; s < r.shots.size(); ++s)
    dim.shots[s].image.colRange(0, split).copyTo(r.shots[s].image.colRange(0, split));
  ReconOptions opt;
  CameraMaps maps;
  const Errors take = errors(r, opt, maps);
  const json take_filters = maps.info["parameters"]["normal_filters"];
  const cv::Mat take_specular = maps.normal_specular.clone();
  opt.per_region_filter = true;
  const Errors regional = errors(r, opt, maps);
  const json filters = maps.info["parameters"]["normal_filters"];
  for (const char* m : {"diffuse", "specular"}) {
    SCOPED_TRACE(m);
    ASSERT_TRUE(filters[m].contains("regions"));
    const json& g = filters[m]["regions"];
    std::printf("%s per region: %s\n", m, g.dump().c_str());
    EXPECT_EQ(filters[m]["sigma_px"], take_filters[m]["sigma_px"]);
    EXPECT_LE(g["min_sigma_px"].get<double>(), g["median_sigma_px"].get<double>());
    EXPECT_LE(g["median_sigma_px"].get<double>(), g["max_sigma_px"].get<double>());
    double fractions = 0;
    for (const auto& [w, f] : g["fraction_of_tiles"].items()) fractions += f.get<double>();
    EXPECT_NEAR(fractions, 1.0, 1e-9);
  }
  const json& spec = filters["specular"]["regions"];
  ASSERT_EQ(spec["filtered_at_px"].size(), 2u) << "the dim and the bright half should want different widths";
  // Both widths from kWideSigmaPx on: blended on the half-resolution grid.
  if (both_wide) {
    ASSERT_GE(spec["filtered_at_px"][0].get<double>(), 3.0);
  }
  std::printf("per region / per take: diffuse %.3f / %.3f deg, specular %.3f / %.3f deg\n", regional.diffuse,
              take.diffuse, regional.specular, take.specular);
  EXPECT_LE(regional.specular, 1.03 * take.specular);  // measured +1.1 % on this smooth head (3 deg relief)
  EXPECT_LE(regional.diffuse, 1.01 * take.diffuse);
  // No seam: the change from the per-take map (the blend's effect, without
  // most of the noise both share) steps between horizontally adjacent pixels
  // no more on the columns across the tiles' borders than on those in between
  // (a width constant per tile would step there: measured 1.32x with the
  // nearest tile's weight instead of the bilinear one). Inside the head.
  const int step = spec["tile_step_px"].get<int>(), ox = spec["grid_origin_px"][0].get<int>();
  cv::Mat inner;
  cv::erode(maps.mask, inner, cv::getStructuringElement(cv::MORPH_RECT, cv::Size(7, 7)));
  const cv::Mat change = maps.normal_specular - take_specular;
  double border = 0, elsewhere = 0;
  std::size_t n_border = 0, n_elsewhere = 0;
  for (int y = 0; y < change.rows; ++y)
    for (int x = 1; x < change.cols; ++x) {
      if (!inner.at<std::uint8_t>(y, x) || !inner.at<std::uint8_t>(y, x - 1) || std::abs(x - split) < 4) continue;
      const double jump = cv::norm(change.at<cv::Vec3f>(y, x) - change.at<cv::Vec3f>(y, x - 1));
      if (((x - ox) % step + step) % step == 0) {
        border += jump;
        ++n_border;
      } else {
        elsewhere += jump;
        ++n_elsewhere;
      }
    }
  ASSERT_GT(n_border, 100u);
  ASSERT_GT(n_elsewhere, 100u);
  const double ratio = (border / static_cast<double>(n_border)) / (elsewhere / static_cast<double>(n_elsewhere));
  std::printf("step of the change across tile borders / elsewhere: %.3f\n", ratio);
  EXPECT_LT(ratio, 1.15);
}

TEST(AdaptiveFilterPerRegion, DimAndBrightHalvesBlendWithoutSeams) {
  perRegionSplice(Case{"15", 1.0, 3}, Case{"15", 0.25, 3}, false);
}

// Dim and smooth: every tile wants 3 px or more (the grid path).
TEST(AdaptiveFilterPerRegion, WideWidthsBlendOnTheHalfResolutionGrid) {
  perRegionSplice(Case{"15", 0.07, 0.5}, Case{"15", 0.03, 0.5}, true);
}

// The Phong exponent map against the exponent the head was rendered with:
// mean relative error <= 20 % where ks is at least its median, and most of
// those pixels estimated.
class SpecularExponent : public ::testing::TestWithParam<Case> {};

TEST_P(SpecularExponent, WithinAFifthWhereTheSpecularSignalIsStrong) {
  const Case k = GetParam();
  const Rendered r = render(k, 5);
  ReconOptions opt;
  CameraMaps maps;
  ASSERT_TRUE(reconstruction::reconstructCameraInto(r.cam, r.shots, {}, opt, maps).ok());
  ASSERT_FALSE(maps.specular_exponent.empty());
  // The head was rendered with one exponent everywhere.
  const cv::Mat truth_exponent(r.truth_ks.size(), CV_32FC1, cv::Scalar(k.exponent));
  const ExponentError e =
      exponentErrorWhereStrong(maps.specular_exponent, maps.mask, truth_exponent, r.truth_ks, r.truth_mask);
  ASSERT_GT(e.strong, 0u);
  const double rel = e.mean_relative;
  const std::size_t n = e.estimated, strong = e.strong;
  const float median_ks = e.median_ks;
  std::printf("%s-shot, exponent %.0f: mean relative error %.3f over %zu of %zu pixels with ks >= median %.3f; %s\n",
              k.protocol, k.exponent, rel, n, strong, median_ks,
              maps.info["methods"]["specular_exponent"].dump().c_str());
  EXPECT_LE(rel, 0.20);
  EXPECT_GE(n, strong / 2) << "too few pixels estimated";
}

INSTANTIATE_TEST_SUITE_P(ProtocolAndExponent, SpecularExponent,
                         ::testing::Values(Case{"15", 1.0, 3, 20}, Case{"15", 1.0, 3, 40}, Case{"15", 1.0, 3, 80},
                                           Case{"8", 1.0, 3, 20}, Case{"8", 1.0, 3, 40}),
                         [](const ::testing::TestParamInfo<Case>& i) {
                           return std::string("p") + i.param.protocol + "_m" +
                                  std::to_string(static_cast<int>(i.param.exponent));
                         });

INSTANTIATE_TEST_SUITE_P(ExposureReliefProtocol, AdaptiveFilter,
                         ::testing::Values(Case{"15", 1.0, 3}, Case{"15", 0.5, 3}, Case{"15", 0.25, 3},
                                           Case{"15", 1.0, 10}, Case{"15", 0.5, 10}, Case{"15", 0.25, 10},
                                           Case{"15", 1.0, 0.5}, Case{"8", 1.0, 3}, Case{"8", 0.5, 3},
                                           Case{"8", 0.25, 3}, Case{"8", 1.0, 10}, Case{"8", 0.25, 10},
                                           Case{"8", 1.0, 0.5}),
                         [](const ::testing::TestParamInfo<Case>& i) {
                           char name[64];
                           std::snprintf(name, sizeof name, "p%s_exp%03d_relief%02d", i.param.protocol,
                                         static_cast<int>(i.param.exposure * 100), static_cast<int>(i.param.bump_deg * 10));
                           return std::string(name);
                         });

}  // namespace
}  // namespace polarig::recontest
