// See adaptive_filter.h.
#include "adaptive_filter.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <string>
#include <thread>

#include <opencv2/imgproc.hpp>

namespace polarig::reconstruction::detail {
namespace {

using nlohmann::json;

// The family of widths, px. 0 (no filter) costs nothing; the wide end is
// for nearly flat, dim takes (a 6 px Gaussian erases 1-2 mm relief at skin
// resolution, and the estimate chooses it only where there is none).
// The narrow end is dense: skin's specular detail can want 0.4-0.75 px,
// where a Gaussian's neighbour taps change fastest.
constexpr double kFamily[] = {0, 0.4, 0.5, 0.6, 0.75, 0.9, 1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0};
// The local direction u and length L come from the family's widest
// Gaussian (one pixel's own noise barely moves it). Measured: a 2 px smooth
// instead chose narrower widths on flat takes (8-shot, 0.5 deg relief: 1.16x
// the best error against 1.09x).
constexpr int kTile = 48;               // evaluated core of a tile, px
constexpr double kEvalPixels = 131072;  // about this many pixels are evaluated per map
// A width per region: a tile's width is shrunk this far from its own risk
// curve's minimum toward the take's width (one tile's curve is noisy), and a
// tile of fewer valid pixels than this keeps the take's (too few for a
// stable estimate).
constexpr double kRegionShrink = 0.5;
constexpr double kRegionMinPixels = 768;

struct Sums {
  std::vector<double> risk;    // per candidate: sum w (|P (y - f_s)|^2 + (2 h0 / m_s - 1) tr(P C))
  std::vector<double> select;  // per candidate: sum over tiles of pixels x RMS angle
  double trace = 0;            // sum w tr(P C): the unfiltered risk
  double select_trace = 0;
  double pixels = 0;
};

double centreTap(double sigma) {
  if (sigma <= 0) return 1;
  const int r = kernelRadius(sigma);
  const cv::Mat k = cv::getGaussianKernel(2 * r + 1, sigma, CV_64F);
  return k.at<double>(r) * k.at<double>(r);
}

// 3x3 symmetric matrices as 6 numbers: xx, yy, zz, xy, xz, yz.
using Sym = std::array<double, 6>;

double quad(const Sym& m, const double* u) {
  return m[0] * u[0] * u[0] + m[1] * u[1] * u[1] + m[2] * u[2] * u[2] +
         2 * (m[3] * u[0] * u[1] + m[4] * u[0] * u[2] + m[5] * u[1] * u[2]);
}

}  // namespace

int kernelRadius(double sigma_px) { return static_cast<int>(std::ceil(2.5 * sigma_px)); }

double smoothingAmount(double sigma_px) { return 1 - centreTap(sigma_px); }

void WidthMap::weightRow(int y, int cols, float* out) const {
  const int gr = weight.rows, gc = weight.cols;
  const double fy = std::clamp((y - cy0) / step, 0.0, static_cast<double>(gr - 1));
  const int iy = static_cast<int>(fy), iy1 = std::min(iy + 1, gr - 1);
  const float ty = static_cast<float>(fy - iy);
  const float* r0 = weight.ptr<float>(iy);
  const float* r1 = weight.ptr<float>(iy1);
  const double inv_step = 1.0 / step;
  for (int x = 0; x < cols; ++x) {
    const double fx = std::clamp((x - cx0) * inv_step, 0.0, static_cast<double>(gc - 1));
    const int ix = static_cast<int>(fx), ix1 = std::min(ix + 1, gc - 1);
    const float tx = static_cast<float>(fx - ix);
    const float a = r0[ix] + (r0[ix1] - r0[ix]) * tx, b = r1[ix] + (r1[ix1] - r1[ix]) * tx;
    out[x] = a + (b - a) * ty;
  }
}

WidthChoice chooseWidth(const cv::Mat& vectors, const cv::Mat& mask, const std::array<Lin, 3>& num,
                        const NoiseModel& noise, double max_sigma_px, int threads, bool per_region) {
  std::vector<double> family;
  for (double s : kFamily)
    if (s <= max_sigma_px + 1e-9) family.push_back(s);
  const std::size_t nc = family.size();
  const double wide = family.back() > 0 ? family.back() : 1.0;  // the direction u and the weights
  const int pad = kernelRadius(wide);

  // Noise covariance of the numerators: C = sum_k var_k M_k + var_dark M_dark,
  // M_k = c_k c_k^T over the three components' coefficients of buffer k.
  const std::size_t nb = noise.images->size();
  std::vector<Sym> mk(nb, Sym{});
  std::array<double, 3> csum{0, 0, 0};
  for (int a = 0; a < 3; ++a)
    for (const Term& t : num[static_cast<std::size_t>(a)]) csum[static_cast<std::size_t>(a)] += t.c;
  for (std::size_t k = 0; k < nb; ++k) {
    double c[3] = {0, 0, 0};
    for (int a = 0; a < 3; ++a)
      for (const Term& t : num[static_cast<std::size_t>(a)])
        if (static_cast<std::size_t>(t.buf) == k) c[a] += t.c;
    mk[k] = {c[0] * c[0], c[1] * c[1], c[2] * c[2], c[0] * c[1], c[0] * c[2], c[1] * c[2]};
  }
  const Sym md = {csum[0] * csum[0], csum[1] * csum[1], csum[2] * csum[2],
                  csum[0] * csum[1], csum[0] * csum[2], csum[1] * csum[2]};
  const double dark_var = noise.dark ? noise.read_var : 0.0;

  // Tiles on a grid over the frame, spaced so about kEvalPixels are evaluated.
  const double valid = cv::countNonZero(mask);
  const double fraction = valid > 0 ? std::min(1.0, kEvalPixels / valid) : 1.0;
  const int step = std::max(kTile, static_cast<int>(std::lround(kTile / std::sqrt(fraction))));
  std::vector<cv::Rect> tiles;
  std::vector<cv::Point> tile_cell;  // the tile's place in the grid
  const int ox = (vectors.cols % step) / 2, oy = (vectors.rows % step) / 2;
  int grid_cols = 0, grid_rows = 0;
  for (int y = oy; y < vectors.rows; y += step, ++grid_rows) {
    grid_cols = 0;
    for (int x = ox; x < vectors.cols; x += step, ++grid_cols) {
      const cv::Rect core = cv::Rect(x, y, kTile, kTile) & cv::Rect(0, 0, vectors.cols, vectors.rows);
      if (core.area() > 0 && cv::countNonZero(mask(core)) > 0) {
        tiles.push_back(core);
        tile_cell.emplace_back(grid_cols, grid_rows);
      }
    }
  }
  // Per tile: its selection term per candidate and its evaluated pixels.
  std::vector<std::vector<double>> tile_select(per_region ? tiles.size() : 0);
  std::vector<double> tile_pixels(tiles.size(), 0.0);
  std::vector<double> h0(nc);
  for (std::size_t c = 0; c < nc; ++c) h0[c] = centreTap(family[c]);

  threads = std::clamp(threads, 1, std::max(1, static_cast<int>(tiles.size())));
  std::vector<Sums> sums(static_cast<std::size_t>(threads));
  std::atomic<std::size_t> next{0};
  auto work = [&](int t) {
    Sums& s = sums[static_cast<std::size_t>(t)];
    s.risk.assign(nc, 0.0);
    s.select.assign(nc, 0.0);
    cv::Mat smooth, smooth_m, filtered, filtered_m, tile_m;
    for (std::size_t i; (i = next.fetch_add(1)) < tiles.size();) {
      const cv::Rect core = tiles[i];
      const cv::Rect padded =
          cv::Rect(core.x - pad, core.y - pad, core.width + 2 * pad, core.height + 2 * pad) &
          cv::Rect(0, 0, vectors.cols, vectors.rows);
      const cv::Rect inner(core.x - padded.x, core.y - padded.y, core.width, core.height);
      const cv::Mat tile = vectors(padded);
      mask(padded).convertTo(tile_m, CV_32F, 1.0 / 255);
      // Filtered only at the core: an ROI's filter reads its neighbours
      // from the parent (the padded tile), so this equals filtering the
      // padded tile and cutting out the core, at (48 / 78)^2 of the work.
      const cv::Mat tile_core = tile(inner), tile_m_core = tile_m(inner);
      const int r = kernelRadius(wide);
      const cv::Size wk(2 * r + 1, 2 * r + 1);
      cv::GaussianBlur(tile_core, smooth, wk, wide, wide, cv::BORDER_REPLICATE);
      cv::GaussianBlur(tile_m_core, smooth_m, wk, wide, wide, cv::BORDER_REPLICATE);
      // Per evaluated pixel (every valid one: the mask's edge counts, where a
      // wide filter mixes in the far side of the limb): u (unit, from the
      // wide smooth), w = 1 / L^2 with L the local mean length (normalised
      // convolution), tr(P C) from the noise model.
      struct Px {
        int x, y;
        double u[3], w, tr;
      };
      std::vector<Px> px;
      double tile_trace = 0;
      for (int y = 0; y < core.height; ++y) {
        const std::uint8_t* mrow = mask.ptr<std::uint8_t>(core.y + y) + core.x;
        const float* sm = smooth.ptr<float>(y);
        const float* smm = smooth_m.ptr<float>(y);
        for (int x = 0; x < core.width; ++x) {
          if (!mrow[x] || !(smm[x] > 0)) continue;
          const double v[3] = {sm[3 * x + 2], sm[3 * x + 1], sm[3 * x + 0]};
          const double l2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
          if (!(l2 > 0)) continue;
          const double inv = 1.0 / std::sqrt(l2);
          Px p{inner.x + x, inner.y + y, {v[0] * inv, v[1] * inv, v[2] * inv}, smm[x] * smm[x] / l2, 0};
          const int gx = core.x + x, gy = core.y + y;
          const double d = noise.dark ? noise.dark->at<std::uint16_t>(gy, gx) : noise.offset;
          double tr = 0;
          for (std::size_t k = 0; k < nb; ++k) {
            const double value = (*noise.images)[k]->at<std::uint16_t>(gy, gx) - d;
            const double var = std::max(value, 0.0) * noise.inv_epd + noise.read_var;
            tr += var * (mk[k][0] + mk[k][1] + mk[k][2] - quad(mk[k], p.u));
          }
          p.tr = tr + dark_var * (md[0] + md[1] + md[2] - quad(md, p.u));
          s.trace += p.w * p.tr;
          tile_trace += p.w * p.tr;
          s.pixels += 1;
          px.push_back(p);
        }
      }
      if (px.empty()) continue;
      // The width is chosen for the mean angle, which the rule is on, not
      // the mean squared angle SURE estimates: each tile counts as its pixels
      // times its RMS angle, sqrt of its own SURE (the tile's error is about
      // homogeneous; across tiles the signal and the detail differ). With the
      // squared angle, the tiles of most noise (low specular albedo, grazing
      // views) decided for all.
      const double n_tile = static_cast<double>(px.size());
      auto tileTerm = [&](double sum) { return n_tile * std::sqrt(std::max(sum / n_tile, 0.0)); };
      s.select_trace += tileTerm(tile_trace);
      tile_pixels[i] = n_tile;
      if (per_region) {
        tile_select[i].assign(nc, 0.0);
        tile_select[i][0] = tileTerm(tile_trace);
      }
      for (std::size_t c = 1; c < nc; ++c) {
        const double sg = family[c];
        const int rc = kernelRadius(sg);
        const cv::Size kc(2 * rc + 1, 2 * rc + 1);
        cv::GaussianBlur(tile_core, filtered, kc, sg, sg, cv::BORDER_REPLICATE);
        cv::GaussianBlur(tile_m_core, filtered_m, kc, sg, sg, cv::BORDER_REPLICATE);
        // f = H y / H m, linear in y (the mask is not noise): df_i/dy_i = h0 / m_i.
        double acc = 0;
        for (const Px& p : px) {
          const float* yv = tile.ptr<float>(p.y) + 3 * p.x;
          const float* fv = filtered.ptr<float>(p.y - inner.y) + 3 * (p.x - inner.x);
          const double ms = filtered_m.at<float>(p.y - inner.y, p.x - inner.x);
          if (!(ms > 0)) continue;
          const double e[3] = {yv[2] - fv[2] / ms, yv[1] - fv[1] / ms, yv[0] - fv[0] / ms};
          const double along = e[0] * p.u[0] + e[1] * p.u[1] + e[2] * p.u[2];
          const double pr = e[0] * e[0] + e[1] * e[1] + e[2] * e[2] - along * along + (2 * h0[c] / ms - 1) * p.tr;
          acc += p.w * pr;
        }
        s.risk[c] += acc;
        s.select[c] += tileTerm(acc);
        if (per_region) tile_select[i][c] = tileTerm(acc);
      }
    }
  };
  std::vector<std::thread> pool;
  for (int t = 1; t < threads; ++t) pool.emplace_back(work, t);
  work(0);
  for (auto& th : pool) th.join();

  Sums total;
  total.risk.assign(nc, 0.0);
  total.select.assign(nc, 0.0);
  for (const Sums& s : sums) {
    for (std::size_t c = 0; c < nc && c < s.risk.size(); ++c) {
      total.risk[c] += s.risk[c];
      total.select[c] += s.select[c];
    }
    total.trace += s.trace;
    total.select_trace += s.select_trace;
    total.pixels += s.pixels;
  }
  total.risk[0] = total.trace;
  total.select[0] = total.select_trace;
  WidthChoice out;
  json cands = json::array();
  if (total.pixels < 1) {
    out.sigma_px = 0;
    out.info = {{"method", "sure"}, {"sigma_px", 0}, {"evaluated_pixels", 0},
                {"note", "no valid pixel to evaluate: unfiltered"}};
    return out;
  }
  // Mean squared angle (radians^2) of the filtered vectors' direction.
  std::vector<double> risk(nc), select(nc);
  for (std::size_t c = 0; c < nc; ++c) risk[c] = total.risk[c] / total.pixels;
  for (std::size_t c = 0; c < nc; ++c) select[c] = total.select[c] / total.pixels;
  const std::size_t best = static_cast<std::size_t>(std::min_element(select.begin(), select.end()) - select.begin());
  double sigma = family[best];
  double best_risk = risk[best];
  // A parabola through the minimum and its neighbours, in the amount of
  // smoothing t = 1 - h0(sigma) (h0 the centre tap) rather than in sigma:
  // below about 0.75 px the kernel's neighbour taps, and the risk with them,
  // change far from quadratically in sigma (a parabola in sigma through 0,
  // 0.5, 0.75 put the minimum at 0.34 px, where the filter does nothing).
  // `risk_at` (when set): the reported risk (mean squared angle) there.
  auto refine = [&](const std::vector<double>& sel, std::size_t b, double* risk_at) {
    if (!(b > 0 && b + 1 < nc)) return family[b];
    auto amount = [&](std::size_t c) { return 1 - h0[c]; };
    const double x0 = amount(b - 1), x1 = amount(b), x2 = amount(b + 1);
    const double y0 = sel[b - 1], y1 = sel[b], y2 = sel[b + 1];
    const double d01 = (y1 - y0) / (x1 - x0), d12 = (y2 - y1) / (x2 - x1);
    const double a = (d12 - d01) / (x2 - x0);
    if (!(a > 0 && x0 < x1 && x1 < x2)) return family[b];
    const double bb = d01 - a * (x0 + x1);
    const double t = std::clamp(-bb / (2 * a), x0, x2);
    if (risk_at) {
      const double r0 = risk[b - 1], r1 = risk[b], r2 = risk[b + 1];
      const double e01 = (r1 - r0) / (x1 - x0), e12 = (r2 - r1) / (x2 - x1);
      *risk_at = std::max(0.0, r1 + e01 * (t - x1) + (e12 - e01) / (x2 - x0) * (t - x0) * (t - x1));
    }
    // Back to sigma: 1 - h0 grows with sigma; bisection between the neighbours.
    double lo = family[b - 1], hi = family[b + 1];
    for (int i = 0; i < 40; ++i) {
      const double mid = 0.5 * (lo + hi);
      (1 - centreTap(mid) < t ? lo : hi) = mid;
    }
    return 0.5 * (lo + hi);
  };
  const double take_sigma = refine(select, best, &best_risk);
  sigma = take_sigma;
  auto deg = [](double r2) { return std::sqrt(std::max(0.0, r2)) * 180.0 / M_PI; };
  for (std::size_t c = 0; c < nc; ++c) cands.push_back({{"sigma_px", family[c]}, {"rms_deg", deg(risk[c])}});
  out.sigma_px = sigma;
  out.info = {{"method", "sure"},
              {"sigma_px", sigma},
              {"estimated_rms_deg", deg(best_risk)},
              {"unfiltered_rms_deg", deg(risk[0])},
              {"at_family_edge", best + 1 == nc && nc > 1},
              {"evaluated_pixels", total.pixels},
              {"candidates", cands}};
  if (!per_region) return out;

  // A width per region: each tile of enough pixels takes the width half-way
  // (in sigma) between its own risk curve's minimum and the take's width, the
  // rest keep the take's. Measured on the skin takes (docs/reconstruction.md
  // "A width per region"): the tile's own minimum alone was worse than the
  // take's width on relief-free takes (specular +5.5 %: a tile's curve is
  // noisy), a 3x3 median over the tiles or keeping the take's width unless a
  // tile gains 3 % lost most of the gain on relief (1.2 % at best, against
  // 10.6 % half-way).
  cv::Mat regular(grid_rows, grid_cols, CV_64F, cv::Scalar(take_sigma));
  std::vector<double> widths;
  int own_estimate = 0, kept_few = 0;
  for (std::size_t i = 0; i < tiles.size(); ++i) {
    if (tile_pixels[i] < 1) continue;
    double w = take_sigma;
    if (tile_pixels[i] < kRegionMinPixels) {
      ++kept_few;
    } else {
      const std::vector<double>& sel = tile_select[i];
      const std::size_t bc = static_cast<std::size_t>(std::min_element(sel.begin(), sel.end()) - sel.begin());
      w = take_sigma + kRegionShrink * (refine(sel, bc, nullptr) - take_sigma);
      ++own_estimate;
    }
    regular.at<double>(tile_cell[i]) = w;
    widths.push_back(w);
  }
  if (widths.empty()) return out;
  WidthMap& map = out.regions;
  map.lo = *std::min_element(widths.begin(), widths.end());
  map.hi = *std::max_element(widths.begin(), widths.end());
  map.step = step;
  map.cx0 = ox + 0.5 * kTile;
  map.cy0 = oy + 0.5 * kTile;
  const double t_lo = smoothingAmount(map.lo), t_hi = smoothingAmount(map.hi);
  if (map.hi > map.lo) {
    map.weight.create(grid_rows, grid_cols, CV_32F);
    for (int gy = 0; gy < grid_rows; ++gy)
      for (int gx = 0; gx < grid_cols; ++gx)
        map.weight.at<float>(gy, gx) =
            static_cast<float>((smoothingAmount(regular.at<double>(gy, gx)) - t_lo) / (t_hi - t_lo));
  }
  // Summary: the widths' spread and the fraction of tiles per width (the
  // take's own, else the nearest of the family).
  json per_width = json::object();
  const double n = static_cast<double>(widths.size());
  for (double w : widths) {
    std::string key = "take";
    if (std::abs(w - take_sigma) > 1e-9) {
      const double* nearest = &family[0];
      for (const double& f : family)
        if (std::abs(f - w) < std::abs(*nearest - w)) nearest = &f;
      char buf[16];
      std::snprintf(buf, sizeof buf, "%.2f", *nearest);
      key = buf;
    }
    per_width[key] = per_width.value(key, 0.0) + 1.0 / n;
  }
  std::vector<double> sorted = widths;
  std::sort(sorted.begin(), sorted.end());
  out.info["regions"] = {{"tiles", widths.size()},
                         {"tile_px", kTile},
                         {"tile_step_px", step},
                         {"grid_origin_px", json::array({ox, oy})},
                         {"own_estimate", own_estimate},
                         {"kept_take_few_pixels", kept_few},
                         {"min_sigma_px", sorted.front()},
                         {"median_sigma_px", sorted[sorted.size() / 2]},
                         {"max_sigma_px", sorted.back()},
                         {"filtered_at_px", map.active() ? json::array({map.lo, map.hi}) : json::array({take_sigma})},
                         {"fraction_of_tiles", per_width}};
  return out;
}

}  // namespace polarig::reconstruction::detail
