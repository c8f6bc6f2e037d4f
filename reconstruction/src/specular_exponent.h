// Internal: the specular (Phong) exponent from the gradient shots
// (docs/reconstruction.md "Specular exponent").
//
// Under a spherical gradient a Phong lobe of exponent m answers with
// S_a = ks (1/2 + c r_a / 2), c = (m + 1) / (m + 2) (the lobe's mean cosine),
// so the reflection-vector numerator's length over S_full is c, and
// m = (2c - 1) / (1 - c). c is near 1 (m = 40: c = 0.976; dm/dc = 1 / (1 - c)^2
// = 1764), so it is estimated over a window: c^2 = sum(|r|^2 - tr C) /
// sum(S_full^2 - var S_full) over a Gaussian window of about 6 px (on a 4x
// decimated grid), both sums debiased by the noise model, which keeps the
// ratio right where ks varies inside the window. Where the noise model says
// the estimate's relative error exceeds kMaxRelativeError, or m falls outside
// [kMinExponent, kMaxExponent], the map is 0.
#pragma once

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

namespace polarig::reconstruction::detail {

constexpr int kExponentBlock = 4;  // moments summed over 4x4 pixel blocks
constexpr double kMinExponent = 1;
constexpr double kMaxExponent = 400;
constexpr double kMaxRelativeError = 0.25;

// `block_sums`: CV_32FC4, one entry per kExponentBlock^2 pixel block, the
// sums over its valid pixels of (|r|^2 - tr C, S_full^2 - var S_full, tr C,
// 1). Writes `exponent` (CV_32FC1, the size of `mask`, 0 where not
// estimated) and returns what recon.json says about it.
nlohmann::json estimateExponent(const cv::Mat& block_sums, const cv::Mat& mask, cv::Mat& exponent);

}  // namespace polarig::reconstruction::detail
