// Internal: the width of the normal filter chosen per take from the data and
// the noise model, without truth (docs/reconstruction.md "Denoising").
//
// The filter is a Gaussian H_s over the unnormalised normal vectors y (the
// gradient numerators, or the reflection-vector numerators for specular);
// only the direction of H_s y is kept, which is that of the normalised
// convolution f_s = H_s y / H_s m (m the valid mask, 0/1), linear in y.
// Its risk in direction is estimated by Stein's unbiased risk estimate on the
// component of the error perpendicular to the local direction u (from a
// wide smooth), weighted by 1 / L^2 (L the local mean length) so the sum is
// of squared angles:
//   R(s) = sum_i w_i ( |P_i (y_i - f_s,i)|^2 + (2 h0(s) / (H_s m)_i - 1) tr(P_i C_i) )
// with P_i = I - u_i u_i^T, h0(s) the centre tap of H_s and C_i the 3x3 noise
// covariance of y_i from the plan's linear combinations and the noise model
// (variance = value / electrons_per_dn + read noise^2 per shot, the dark
// frame's noise shared by every shot). E R(s) = sum_i w_i E|P_i (f_s - x)_i|^2
// for Gaussian noise independent between pixels. R is evaluated on tiles
// spread over the valid region, every valid pixel of a tile (the mask's edge
// too: there a wide filter mixes in the far side of a limb), for a family
// of widths. The width minimises the sum over tiles of (pixels x the tile's
// RMS angle, sqrt of its SURE): the mean angle, which the rule is on, rather
// than the mean squared angle; the minimum, refined by a parabola in the
// amount of smoothing 1 - h0(sigma), is the width.
#pragma once

#include <array>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "plan.h"

namespace polarig::reconstruction::detail {

// What the noise of one dark-subtracted shot buffer is, per pixel.
struct NoiseModel {
  const std::vector<const cv::Mat*>* images = nullptr;  // Plan::bufs order, CV_16UC1
  const cv::Mat* dark = nullptr;  // subtracted from every buffer when set
  float offset = 0;               // black level (+ ambient) when there is no dark
  float inv_epd = 0;              // 1 / electrons_per_dn
  float read_var = 4;             // one frame's read noise variance, DN^2 (+ ambient photons without dark)
};

// A width per region: the width each evaluated tile chose (regularised), as
// a weight between two filtered maps, interpolated bilinearly between the
// tiles' centres so the blend has no seam (docs/reconstruction.md "A width
// per region"). Empty (lo == hi) when every tile kept the take's width.
struct WidthMap {
  double lo = 0, hi = 0;  // the two widths the maps are filtered at, px
  int step = 0;           // tile grid spacing, px
  double cx0 = 0, cy0 = 0;  // centre of the grid's first tile, px
  cv::Mat weight;         // CV_32F, grid rows x cols: 0 = lo, 1 = hi, in the amount of smoothing 1 - h0
  bool active() const { return hi > lo && !weight.empty(); }
  // Row y of the per-pixel weight toward `hi` into out[0..cols).
  void weightRow(int y, int cols, float* out) const;
};

struct WidthChoice {
  double sigma_px = 0;
  nlohmann::json info;  // method, chosen width, candidates and their risk, estimated residual error
  WidthMap regions;     // set when chooseWidth was asked for a width per region
};

// `vectors`: CV_32FC3 (z, y, x), zero where `mask` is 0. `num`: the plan's
// numerators of those vectors (x, y, z). `max_sigma_px` bounds the family.
// `per_region`: also a width per tile (WidthChoice::regions, info "regions").
WidthChoice chooseWidth(const cv::Mat& vectors, const cv::Mat& mask, const std::array<Lin, 3>& num,
                        const NoiseModel& noise, double max_sigma_px, int threads, bool per_region = false);

// 1 - the centre tap of the 2D Gaussian of sigma_px as finishNormals cuts it:
// the amount of smoothing (0 for no filter), in which widths are interpolated.
double smoothingAmount(double sigma_px);

// The filter of finishNormals: radius ceil(2.5 sigma), BORDER_REPLICATE.
int kernelRadius(double sigma_px);

}  // namespace polarig::reconstruction::detail
