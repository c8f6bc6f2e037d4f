// See gaussian.h.
#include "gaussian.h"

#include <algorithm>
#include <cstdint>
#include <cmath>
#include <thread>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "adaptive_filter.h"
#include "map_io.h"

namespace polarig::reconstruction::detail {
namespace {

template <typename F>
void parallelRows(int height, int threads, F&& f) {
  threads = std::clamp(threads, 1, std::max(1, height));
  std::vector<std::thread> pool;
  for (int t = 1; t < threads; ++t) pool.emplace_back([&, t] { f(height * t / threads, height * (t + 1) / threads); });
  f(0, height / threads);
  for (auto& th : pool) th.join();
}

// OpenCV's separable Gaussian on bands of rows: a band ROI reads its
// neighbour rows from the parent image, so the result equals one whole-image
// pass (OpenCV's filter is single-threaded here).
void bandedGaussian(const cv::Mat& src, cv::Mat& dst, int radius, double sigma, int threads) {
  createHuge(dst, src.rows, src.cols, src.type());
  const cv::Size ksize(2 * radius + 1, 2 * radius + 1);
  parallelRows(src.rows, threads, [&](int y0, int y1) {
    if (y1 <= y0) return;
    cv::Mat out = dst.rowRange(y0, y1);
    cv::GaussianBlur(src.rowRange(y0, y1), out, ksize, sigma, sigma, cv::BORDER_REPLICATE);
  });
}

// One row's interior outputs [i0, i1) of the horizontal binomial at even
// columns, CH channels known at compile time (so the loop vectorises).
template <int CH>
void decimateRow(const float* __restrict t, float* __restrict o, int i0, int i1) {
  constexpr float k0 = 1.0f / 16, k1 = 4.0f / 16, k2 = 6.0f / 16;
  for (int i = i0; i < i1; ++i) {
    const float* q = t + static_cast<std::ptrdiff_t>(2 * i - 2) * CH;
    for (int c = 0; c < CH; ++c)
      o[i * CH + c] = k0 * (q[c] + q[4 * CH + c]) + k1 * (q[CH + c] + q[3 * CH + c]) + k2 * q[2 * CH + c];
  }
}

// One row's interior outputs: low-res columns [i0, i1) give full-res
// columns 2i and 2i + 1 (i - 1 and i + 1 exist).
template <int CH>
void expandInterior(const float* __restrict t, float* __restrict o, int i0, int i1) {
  for (int i = i0; i < i1; ++i) {
    const float* c = t + static_cast<std::ptrdiff_t>(i) * CH;
    float* d = o + static_cast<std::ptrdiff_t>(2 * i) * CH;
    for (int k = 0; k < CH; ++k) {
      d[k] = 0.125f * (c[k - CH] + c[k + CH]) + 0.75f * c[k];
      d[CH + k] = 0.5f * (c[k] + c[k + CH]);
    }
  }
}

// [1 4 6 4 1] / 16 in both directions, sampled at even rows and columns
// (output (j, i) is centred on input (2j, 2i)), borders replicated.
void binomialDecimate(const cv::Mat& src, cv::Mat& low, int threads) {
  const int ch = src.channels(), w = src.cols, h = src.rows;
  const int wl = (w + 1) / 2, hl = (h + 1) / 2;
  createHuge(low, hl, wl, src.type());
  constexpr float k0 = 1.0f / 16, k1 = 4.0f / 16, k2 = 6.0f / 16;
  parallelRows(hl, threads, [&](int j0, int j1) {
    std::vector<float> tmp(static_cast<std::size_t>(ch) * static_cast<std::size_t>(w));
    float* __restrict t = tmp.data();
    const int n = ch * w;
    for (int j = j0; j < j1; ++j) {
      const float* r[5];
      for (int a = 0; a < 5; ++a) r[a] = src.ptr<float>(std::clamp(2 * j + a - 2, 0, h - 1));
      const float *__restrict p0 = r[0], *__restrict p1 = r[1], *__restrict p2 = r[2], *__restrict p3 = r[3],
                                *__restrict p4 = r[4];
      for (int k = 0; k < n; ++k) t[k] = k0 * (p0[k] + p4[k]) + k1 * (p1[k] + p3[k]) + k2 * p2[k];
      float* __restrict o = low.ptr<float>(j);
      // Interior columns (no clamping): i in [1, (w - 3) / 2].
      const int i_end = std::max(1, (w - 3) / 2 + 1);
      if (ch == 3) decimateRow<3>(t, o, 1, i_end);
      else if (ch == 1) decimateRow<1>(t, o, 1, i_end);
      for (int i = 0; i < wl; ++i) {
        const int x = 2 * i;
        if (x >= 2 && x + 2 < w) {
          if (ch == 1 || ch == 3) continue;  // done above
          const float* q = t + static_cast<std::ptrdiff_t>(x - 2) * ch;
          for (int c = 0; c < ch; ++c)
            o[i * ch + c] = k0 * (q[c] + q[4 * ch + c]) + k1 * (q[ch + c] + q[3 * ch + c]) + k2 * q[2 * ch + c];
        } else {
          const int xs[5] = {std::clamp(x - 2, 0, w - 1), std::clamp(x - 1, 0, w - 1), x, std::min(x + 1, w - 1),
                             std::min(x + 2, w - 1)};
          for (int c = 0; c < ch; ++c)
            o[i * ch + c] = k0 * (t[xs[0] * ch + c] + t[xs[4] * ch + c]) +
                            k1 * (t[xs[1] * ch + c] + t[xs[3] * ch + c]) + k2 * t[xs[2] * ch + c];
        }
      }
    }
  });
}

// The half-resolution grid back to dst's size by the binomial expansion
// (samples at even positions, zeros between, then [1 4 6 4 1] / 8): even
// positions take (l[i-1] + 6 l[i] + l[i+1]) / 8, odd ones (l[i] + l[i+1]) / 2.
// It adds a variance of 1 px^2 at every position (linear interpolation adds
// 0 or 1 by parity) and passes the grid's images at 0.5 - f cycles/px by
// sin^4(pi f), against sin^2 for linear interpolation: at 3 px linear
// interpolation put the impulse response 6.4 % of its peak off, this 1.3 %.
void upsampleBinomial(const HalfResGrid& grid, cv::Mat& dst, int threads) {
  createHuge(dst, grid.size.height, grid.size.width, grid.filtered.type());
  parallelRows(grid.size.height, threads, [&](int y0, int y1) {
    std::vector<float> tmp;
    for (int y = y0; y < y1; ++y) expandRow(grid, y, dst.ptr<float>(y), tmp);
  });
}

}  // namespace

void halfResGrid(const cv::Mat& src, double sigma_px, int threads, HalfResGrid& grid) {
  CV_Assert(src.depth() == CV_32F && sigma_px * sigma_px > 2);
  grid.size = src.size();
  binomialDecimate(src, grid.low, threads);
  // Variance: decimation 1 + expansion 1 + (2 sigma_l)^2.
  const double sigma_l = std::sqrt(sigma_px * sigma_px - 2) / 2;
  bandedGaussian(grid.low, grid.filtered, static_cast<int>(std::ceil(3 * sigma_l)), sigma_l, threads);
}

void filterGrid(const HalfResGrid& grid, double sigma_px, int threads, cv::Mat& filtered) {
  CV_Assert(sigma_px * sigma_px > 2);
  const double sigma_l = std::sqrt(sigma_px * sigma_px - 2) / 2;
  bandedGaussian(grid.low, filtered, static_cast<int>(std::ceil(3 * sigma_l)), sigma_l, threads);
}

void expandRow(const HalfResGrid& grid, int y, float* row, std::vector<float>& tmp) {
  const cv::Mat& low = grid.filtered;
  const int ch = low.channels(), wl = low.cols, hl = low.rows, w = grid.size.width;
  tmp.resize(static_cast<std::size_t>(ch) * static_cast<std::size_t>(wl));
  float* __restrict t = tmp.data();
  const int n = ch * wl;
  const int j = y / 2;
  const float* __restrict a = low.ptr<float>(j);
  const float* __restrict b = low.ptr<float>(std::min(j + 1, hl - 1));
  if (y % 2 == 0) {
    const float* __restrict p = low.ptr<float>(std::max(j - 1, 0));
    for (int k = 0; k < n; ++k) t[k] = 0.125f * (p[k] + b[k]) + 0.75f * a[k];
  } else {
    for (int k = 0; k < n; ++k) t[k] = 0.5f * (a[k] + b[k]);
  }
  float* __restrict o = row;
  // Interior: i - 1 and i + 1 exist and 2i + 1 < w.
  const int i_end = std::max(1, std::min(wl - 1, (w - 2) / 2 + 1));
  if (ch == 3) expandInterior<3>(t, o, 1, i_end);
  else if (ch == 1) expandInterior<1>(t, o, 1, i_end);
  for (int i = 0; i < wl; ++i) {
    if ((ch == 1 || ch == 3) && i >= 1 && i < i_end) continue;  // done above
    const int x = 2 * i;
    const float* p = t + static_cast<std::ptrdiff_t>(std::max(i - 1, 0)) * ch;
    const float* c = t + static_cast<std::ptrdiff_t>(i) * ch;
    const float* q = t + static_cast<std::ptrdiff_t>(std::min(i + 1, wl - 1)) * ch;
    for (int k = 0; k < ch; ++k) o[x * ch + k] = 0.125f * (p[k] + q[k]) + 0.75f * c[k];
    if (x + 1 < w)
      for (int k = 0; k < ch; ++k) o[(x + 1) * ch + k] = 0.5f * (c[k] + q[k]);
  }
}

void gaussianFilterHalfRes(const cv::Mat& src, cv::Mat& dst, double sigma_px, int threads) {
  CV_Assert(src.data != dst.data);
  HalfResGrid grid;
  halfResGrid(src, sigma_px, threads, grid);
  upsampleBinomial(grid, dst, threads);
}

void gaussianFilter(const cv::Mat& src, cv::Mat& dst, double sigma_px, int threads) {
  if (sigma_px >= kWideSigmaPx) return gaussianFilterHalfRes(src, dst, sigma_px, threads);
  bandedGaussian(src, dst, kernelRadius(sigma_px), sigma_px, threads);
}

}  // namespace polarig::reconstruction::detail
