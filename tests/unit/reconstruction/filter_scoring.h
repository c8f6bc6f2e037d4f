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

// What a width per region could gain at best: the angular error summed per
// square tile for every width of a sweep (add() once per width, same masks),
// then each tile takes its own best width, chosen with the truth. An oracle,
// so a lower bound on the error of any per-region rule at these widths.
class RegionOracle {
 public:
  explicit RegionOracle(int tile_px) : tile_(tile_px) {}
  void add(const cv::Mat& est, const cv::Mat& truth, const cv::Mat& mask_a, const cv::Mat& mask_b) {
    const int tx = (est.cols + tile_ - 1) / tile_, ty = (est.rows + tile_ - 1) / tile_;
    std::vector<double> sums(static_cast<std::size_t>(tx * ty), 0.0), n(sums.size(), 0.0);
    for (int y = 0; y < est.rows; ++y)
      for (int x = 0; x < est.cols; ++x) {
        if (!mask_a.at<std::uint8_t>(y, x) || !mask_b.at<std::uint8_t>(y, x)) continue;
        const cv::Vec3f a = est.at<cv::Vec3f>(y, x), b = truth.at<cv::Vec3f>(y, x);
        const double na = cv::norm(a), nb = cv::norm(b);
        if (na <= 0 || nb <= 0) continue;
        const double c = std::clamp(static_cast<double>(a.dot(b)) / (na * nb), -1.0, 1.0);
        const std::size_t t = static_cast<std::size_t>((y / tile_) * tx + x / tile_);
        sums[t] += std::acos(c) * 180 / M_PI;
        n[t] += 1;
      }
    if (best_.empty()) {
      best_ = sums;
      n_ = n;
    } else {
      for (std::size_t t = 0; t < sums.size(); ++t) best_[t] = std::min(best_[t], sums[t]);
    }
  }
  // Mean angular error with every tile at its best width.
  double mean() const {
    double s = 0, n = 0;
    for (std::size_t t = 0; t < best_.size(); ++t) s += best_[t], n += n_[t];
    return n > 0 ? s / n : 0;
  }

 private:
  int tile_;
  std::vector<double> best_, n_;
};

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
