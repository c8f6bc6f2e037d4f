// See specular_exponent.h.
#include "specular_exponent.h"

#include <algorithm>
#include <cmath>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "map_io.h"

namespace polarig::reconstruction::detail {

namespace {
constexpr int kDecimate = kExponentBlock;
constexpr double kWindowSigma = 1.5;  // Gaussian window on the block grid (6 px at full resolution)
}  // namespace

nlohmann::json estimateExponent(const cv::Mat& block_sums, const cv::Mat& mask, cv::Mat& exponent) {
  createHuge(exponent, mask.rows, mask.cols, CV_32FC1);
  exponent.setTo(cv::Scalar::all(0));
  const cv::Size small = block_sums.size();
  cv::Mat low = block_sums * (1.0 / (kDecimate * kDecimate)), win;  // block means
  cv::GaussianBlur(low, win, cv::Size(0, 0), kWindowSigma, kWindowSigma, cv::BORDER_CONSTANT);
  // Effective number of full-resolution pixels in the window (a Gaussian of
  // sigma s holds 4 pi s^2 independent samples' worth), times the valid share.
  const double window_px = 4 * M_PI * kWindowSigma * kWindowSigma * kDecimate * kDecimate;
  cv::Mat m_low(small, CV_32FC1, cv::Scalar::all(0));
  std::size_t estimated_blocks = 0;
  for (int y = 0; y < small.height; ++y) {
    const cv::Vec4f* w = win.ptr<cv::Vec4f>(y);
    const cv::Vec4f* b = low.ptr<cv::Vec4f>(y);
    float* out = m_low.ptr<float>(y);
    for (int x = 0; x < small.width; ++x) {
      const double q = w[x][0], s2 = w[x][1], tr = w[x][2], ok = w[x][3];
      if (b[x][3] < 0.999f || ok <= 0 || s2 <= 0 || q <= 0) continue;  // only blocks fully valid
      const double c = std::sqrt(q / s2);
      if (!(c > 0.5 && c < 1)) continue;
      const double m = (2 * c - 1) / (1 - c);
      // Noise of c: the error along r of one pixel is sqrt(tr C / 3) on a
      // length sqrt(q / ok); over n = window_px * ok pixels.
      const double per_pixel = std::sqrt(tr / 3 / q);
      const double sd_c = c * per_pixel / std::sqrt(window_px * ok);
      const double sd_m = sd_c / ((1 - c) * (1 - c));
      if (m < kMinExponent || m > kMaxExponent || sd_m > kMaxRelativeError * m) continue;
      out[x] = static_cast<float>(m);
      ++estimated_blocks;
    }
  }
  // Back to full resolution: normalised bilinear interpolation of the
  // estimated blocks, kept where every neighbouring block was estimated.
  cv::Mat have = m_low > 0, have_f, up_m, up_have;
  have.convertTo(have_f, CV_32F, 1.0 / 255);
  cv::resize(m_low, up_m, mask.size(), 0, 0, cv::INTER_LINEAR);
  cv::resize(have_f, up_have, mask.size(), 0, 0, cv::INTER_LINEAR);
  std::vector<float> values;
  std::size_t valid = 0;
  for (int y = 0; y < mask.rows; ++y) {
    const float* um = up_m.ptr<float>(y);
    const float* uh = up_have.ptr<float>(y);
    const std::uint8_t* mk = mask.ptr<std::uint8_t>(y);
    float* out = exponent.ptr<float>(y);
    for (int x = 0; x < mask.cols; ++x) {
      valid += mk[x] != 0;
      if (!mk[x] || uh[x] < 0.999f) continue;
      out[x] = um[x] / uh[x];
      if ((x & 3) == 0 && (y & 3) == 0) values.push_back(out[x]);
    }
  }
  std::size_t estimated = static_cast<std::size_t>(cv::countNonZero(exponent));
  double median = 0;
  if (!values.empty()) {
    auto mid = values.begin() + static_cast<std::ptrdiff_t>(values.size() / 2);
    std::nth_element(values.begin(), mid, values.end());
    median = *mid;
  }
  return {{"method", "phong: m = (2c - 1) / (1 - c), c = |r| / S_full over a 6 px window, debiased"},
          {"valid_range", {kMinExponent, kMaxExponent}},
          {"max_relative_error", kMaxRelativeError},
          {"estimated_fraction_of_valid", valid ? static_cast<double>(estimated) / static_cast<double>(valid) : 0.0},
          {"median", median},
          {"blocks", estimated_blocks}};
}

}  // namespace polarig::reconstruction::detail
