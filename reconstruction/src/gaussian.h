// Internal: the Gaussian of the normal filter, direct for narrow widths and
// through a half-resolution grid for wide ones (docs/reconstruction.md
// "Denoising", "The filter's cost").
//
// A direct separable Gaussian costs 2 ceil(2.5 sigma) + 1 taps per pass: at
// the 5-6 px the adaptive filter chooses on smooth, dim takes that is 31 taps,
// several times the rest of a camera's compute. From kWideSigmaPx on the
// filter is instead: a 5-tap binomial (variance 1 px^2) sampled at even rows
// and columns, a Gaussian of sigma_l = sqrt(sigma^2 - 2) / 2 on that
// quarter-size grid (cut at 3 sigma_l), and the binomial expansion back
// (another 1 px^2). The content the binomial lets alias (above 0.25
// cycles/px) is attenuated by the wide Gaussian, and the expansion's images by
// sin^4(pi f): tested against a direct Gaussian (impulse response within
// 1.3 % of its peak from 3 px, 0.3 % from 4 px, directions of a noisy field within a tenth
// of the filter's own error: tests/unit/reconstruction/gaussian_test.cpp).
// Speed: recon_bench (docs/benchmarks.md "Reconstruction").
#pragma once

#include <vector>

#include <opencv2/core.hpp>

namespace polarig::reconstruction::detail {

// Widths from which the half-resolution path is used, px.
constexpr double kWideSigmaPx = 3.0;

// dst = Gaussian of sigma_px over src (CV_32F, any channel count,
// BORDER_REPLICATE), on `threads` threads. Narrow: cut at ceil(2.5 sigma)
// (kernelRadius, as the width choice evaluates it). dst must not alias src.
void gaussianFilter(const cv::Mat& src, cv::Mat& dst, double sigma_px, int threads);

// The half-resolution path in two steps, so that a caller can expand the
// rows as it consumes them (finishNormals does: no full-size intermediate).
struct HalfResGrid {
  cv::Mat low, filtered;  // decimated; then filtered at half resolution
  cv::Size size;          // the full-resolution size
};
void halfResGrid(const cv::Mat& src, double sigma_px, int threads, HalfResGrid& grid);
// grid.low's Gaussian for another width (>= kWideSigmaPx) into `filtered`:
// two wide widths share one decimation (a width per region blends them).
void filterGrid(const HalfResGrid& grid, double sigma_px, int threads, cv::Mat& filtered);
// Row y of the filtered full-resolution image into `row` (size.width x
// channels floats); `tmp` is scratch.
void expandRow(const HalfResGrid& grid, int y, float* row, std::vector<float>& tmp);

// The half-resolution path alone, for any sigma_px > sqrt(2) (tests).
void gaussianFilterHalfRes(const cv::Mat& src, cv::Mat& dst, double sigma_px, int threads);

}  // namespace polarig::reconstruction::detail
