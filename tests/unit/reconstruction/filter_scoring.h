// Scoring shared by the adaptive filter's tests (adaptive_filter_test.cpp on
// the smooth head, skin_accuracy_test.cpp on skin): the best fixed filter
// width found with the truth, and the specular exponent map's error where the
// specular signal is strong.
// Thread-safety: reentrant.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <functional>
#include <vector>

#include <opencv2/core.hpp>

#include "polarig/reconstruction/reconstruct.h"

namespace polarig::recontest {

// Mean angular errors of one reconstruction against the truth, and detail
// fidelity (R^2 of the band below about 5 px).
struct MapErrors {
  double diffuse = 0, specular = 0;
  double diffuse_r2 = 0, specular_r2 = 0;
};

struct BestWidth {
  double diffuse = 1e9, specular = 1e9;  // the smallest mean error of the sweep
  double at_diffuse = 0, at_specular = 0;  // the width that gave it, px
  double diffuse_r2 = 0, specular_r2 = 0;  // detail R^2 at that width
};

// The sweep with the truth: both maps filtered at each fixed width in
// `widths`, scored by `score` (which reconstructs with the options it is
// given); diffuse and specular keep their own best. `each`, when set, sees
// every width's errors.
inline BestWidth bestFixedWidth(const std::vector<double>& widths,
                                const std::function<MapErrors(const reconstruction::ReconOptions&)>& score,
                                const std::function<void(double, const MapErrors&)>& each = {}) {
  BestWidth best;
  for (double w : widths) {
    reconstruction::ReconOptions fixed;
    fixed.diffuse_normal_sigma_px = w;
    fixed.specular_normal_sigma_px = w;
    const MapErrors e = score(fixed);
    if (each) each(w, e);
    if (e.diffuse < best.diffuse) best.diffuse = e.diffuse, best.at_diffuse = w, best.diffuse_r2 = e.diffuse_r2;
    if (e.specular < best.specular) best.specular = e.specular, best.at_specular = w, best.specular_r2 = e.specular_r2;
  }
  return best;
}

struct ExponentError {
  double mean_relative = 1e9;  // over the estimated pixels among the strong ones
  std::size_t estimated = 0;   // strong pixels with an estimate (> 0)
  std::size_t strong = 0;      // valid pixels where the truth's ks >= its median
  float median_ks = 0;
  double truth_min = 0, truth_max = 0;  // the truth's exponent over the strong pixels
};

// The specular exponent map against the truth (`truth_exponent` CV_32FC1, per
// pixel; `truth_ks` the specular albedo it was rendered with; `truth_mask`
// 255 on the head): the median ks over the head, then the mean relative
// error of the map where ks is at least that median and both masks are set.
inline ExponentError exponentErrorWhereStrong(const cv::Mat& exponent, const cv::Mat& mask,
                                              const cv::Mat& truth_exponent, const cv::Mat& truth_ks,
                                              const cv::Mat& truth_mask) {
  ExponentError out;
  std::vector<float> ks;
  for (int p = 0; p < truth_ks.rows * truth_ks.cols; ++p)
    if (truth_mask.at<std::uint8_t>(p)) ks.push_back(truth_ks.at<float>(p));
  if (ks.empty()) return out;
  std::nth_element(ks.begin(), ks.begin() + static_cast<std::ptrdiff_t>(ks.size() / 2), ks.end());
  out.median_ks = ks[ks.size() / 2];
  double sum = 0, lo = 1e9, hi = 0;
  for (int p = 0; p < truth_ks.rows * truth_ks.cols; ++p) {
    if (!truth_mask.at<std::uint8_t>(p) || !mask.at<std::uint8_t>(p) || truth_ks.at<float>(p) < out.median_ks)
      continue;
    ++out.strong;
    const double truth = truth_exponent.at<float>(p);
    lo = std::min(lo, truth);
    hi = std::max(hi, truth);
    const float m = exponent.at<float>(p);
    if (m <= 0) continue;
    sum += std::abs(m - truth) / truth;
    ++out.estimated;
  }
  out.truth_min = lo;
  out.truth_max = hi;
  if (out.estimated) out.mean_relative = sum / static_cast<double>(out.estimated);
  return out;
}

}  // namespace polarig::recontest
