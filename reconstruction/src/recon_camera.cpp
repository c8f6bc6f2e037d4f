// The per-pixel work of one camera: rows split into one band per thread, each
// row in chunks of kChunk pixels through plain float scratch arrays so every
// loop is a straight pass g++ vectorises (this file is built with -O3
// -fno-math-errno, see CMakeLists.txt). No allocation per pixel, no virtual calls.
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <thread>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "adaptive_filter.h"
#include "gaussian.h"
#include "map_io.h"
#include "staged.h"
#include "specular_exponent.h"
#include "plan.h"
#include "polarig/reconstruction/undistort.h"
#include "polarig/reconstruction/reconstruct.h"

namespace polarig::reconstruction {
namespace {

using detail::Lin;
using detail::Plan;
using nlohmann::json;

constexpr int kChunk = 512;  // pixels per pass: ~25 float arrays stay in L1/L2
constexpr int kMotionBlock = 4;  // motion residuals on 4x4 block means (noise / 4)

enum Flag : std::uint8_t { kNoSignal = 1, kSaturated = 2, kSpecularNegative = 4, kZeroVector = 8 };

double nowMs() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

// out = sum c_k b_k over one chunk.
void linComb(float* __restrict out, const Lin& lin, float* const* bufs, int n) {
  if (lin.empty()) {
    std::fill(out, out + n, 0.0f);
    return;
  }
  {
    const float c = lin[0].c;
    const float* __restrict b = bufs[lin[0].buf];
    for (int i = 0; i < n; ++i) out[i] = c * b[i];
  }
  for (std::size_t t = 1; t < lin.size(); ++t) {
    const float c = lin[t].c;
    const float* __restrict b = bufs[lin[t].buf];
    for (int i = 0; i < n; ++i) out[i] += c * b[i];
  }
}

// `val` is the (possibly pre-filtered) value, `raw` the sensor value that
// tells saturation.
void toFloat(float* __restrict out, std::uint8_t* __restrict sat, const std::uint16_t* __restrict val,
             const std::uint16_t* __restrict raw, const float* __restrict dark, std::uint16_t maxv, int n) {
  for (int i = 0; i < n; ++i) {
    out[i] = static_cast<float>(val[i]) - dark[i];
    sat[i] = static_cast<std::uint8_t>(sat[i] | (raw[i] >= maxv ? kSaturated : 0));
  }
}

struct Params {
  float k = 4, inv_epd = 0.25f, rn2 = 4, min_signal = 0, scale = 1;
  // Filtered normals: runBand stores the unnormalised vectors (zero where
  // invalid) and finishNormals() normalises after the spatial filter.
  bool defer_diffuse = false, defer_specular = false;
  // Specular exponent: per-pixel moments (specular_exponent.h). The noise
  // variances of the numerators and of S_full as linear combinations of the
  // buffers (photons) plus constants (read and dark noise).
  bool exponent = false;
  Lin var_num, var_full;
  float var_num_const = 0, var_full_const = 0;
  // View ray in the rig frame for pixel (x, y): dir = x * ax + b(y).
  double rt[9];  // R^T row-major
  double fx = 1, fy = 1, cx = 0, cy = 0;
  // With lens distortion: the view ray of every pixel (CV_32FC3, x y z, rig
  // frame, not unit) instead of the pinhole's linear rows.
  const cv::Mat* rays = nullptr;
};

// halfVectors with one ray per pixel (x y z interleaved).
inline void halfVectorsRays(float* __restrict qx, float* __restrict qy, float* __restrict qz,
                            const float* __restrict ok, int n, const float* __restrict ray) {
  for (int i = 0; i < n; ++i) {
    const float rx = ray[3 * i], ry = ray[3 * i + 1], rz = ray[3 * i + 2];
    const float vinv = -1.0f / std::sqrt(rx * rx + ry * ry + rz * rz);
    const float linv = 1.0f / (std::sqrt(qx[i] * qx[i] + qy[i] * qy[i] + qz[i] * qz[i]) + 1e-30f);
    const float hx = qx[i] * linv + rx * vinv, hy = qy[i] * linv + ry * vinv, hz = qz[i] * linv + rz * vinv;
    const float hinv = ok[i] / (std::sqrt(hx * hx + hy * hy + hz * hz) + 1e-30f);
    qx[i] = hx * hinv;
    qy[i] = hy * hinv;
    qz[i] = hz * hinv;
  }
}

// Reflection vectors (unnormalised) to unit half vectors h = norm(r/|r| + v),
// v the unit vector from the surface toward the camera = -(view ray); the
// view ray of pixel x in this row is x * a + b. Zero where ok is 0.
inline void halfVectors(float* __restrict qx, float* __restrict qy, float* __restrict qz,
                        const float* __restrict ok, int n, float x0, float ax, float ay, float az, float bx,
                        float by, float bz) {
  for (int i = 0; i < n; ++i) {
    const float xf = x0 + static_cast<float>(i);
    const float rx = xf * ax + bx, ry = xf * ay + by, rz = xf * az + bz;
    const float vinv = -1.0f / std::sqrt(rx * rx + ry * ry + rz * rz);
    const float linv = 1.0f / (std::sqrt(qx[i] * qx[i] + qy[i] * qy[i] + qz[i] * qz[i]) + 1e-30f);
    const float hx = qx[i] * linv + rx * vinv, hy = qy[i] * linv + ry * vinv, hz = qz[i] * linv + rz * vinv;
    const float hinv = ok[i] / (std::sqrt(hx * hx + hy * hy + hz * hz) + 1e-30f);
    qx[i] = hx * hinv;
    qy[i] = hy * hinv;
    qz[i] = hz * hinv;
  }
}

// View rays of one row in the rig frame: dir(x) = x * a + b (not unit).
struct RowRays {
  float ax, ay, az, bx, by, bz;
};

struct Outputs {
  float* nd = nullptr;  // CV_32FC3 (z, y, x)
  float* ns = nullptr;
  float* ad = nullptr;
  float* as = nullptr;
  std::uint8_t* mask = nullptr;
  // When Params::exponent: this thread's block sums (specular_exponent.h),
  // kExponentBlock x kExponentBlock pixels per block, 4 floats per block.
  float* moments = nullptr;
  std::size_t moments_stride = 0;  // floats per block row
  std::size_t stride3 = 0, stride1 = 0;  // floats per row; mask bytes per row == stride1
};

RowRays rowRays(const Params& p, int y) {
  const double v_cam = (y - p.cy) / p.fy, u0 = -p.cx / p.fx;
  return {static_cast<float>(p.rt[0] / p.fx), static_cast<float>(p.rt[3] / p.fx),
          static_cast<float>(p.rt[6] / p.fx), static_cast<float>(p.rt[0] * u0 + p.rt[1] * v_cam + p.rt[2]),
          static_cast<float>(p.rt[3] * u0 + p.rt[4] * v_cam + p.rt[5]),
          static_cast<float>(p.rt[6] * u0 + p.rt[7] * v_cam + p.rt[8])};
}

struct Counts {
  std::uint64_t valid = 0, no_signal = 0, saturated = 0, specular_negative = 0;
};

// One thread's rows [y0, y1).
Counts runBand(const Plan& plan, const std::vector<const cv::Mat*>& images,
               const std::vector<const cv::Mat*>& raws, const cv::Mat* dark,
               float black, const Params& p, const Outputs& o, int width, std::uint16_t maxv, int y0, int y1) {
  const int nb = static_cast<int>(plan.bufs.size());
  // Scratch: one block, carved into arrays of kChunk floats.
  const int kArrays = nb + 14;
  std::vector<float> scratch(static_cast<std::size_t>(kArrays) * kChunk);
  std::vector<float*> bufs(static_cast<std::size_t>(nb));
  for (int k = 0; k < nb; ++k) bufs[static_cast<std::size_t>(k)] = scratch.data() + static_cast<std::size_t>(k) * kChunk;
  float* extra = scratch.data() + static_cast<std::size_t>(nb) * kChunk;
  float* darkrow = extra + 0 * kChunk;
  float* fc = extra + 1 * kChunk;
  float* dx = extra + 2 * kChunk;
  float* dy = extra + 3 * kChunk;
  float* dz = extra + 4 * kChunk;
  float* sf = extra + 5 * kChunk;
  float* sx = extra + 6 * kChunk;
  float* sy = extra + 7 * kChunk;
  float* sz = extra + 8 * kChunk;
  float* pmin = extra + 9 * kChunk;
  float* okf = extra + 10 * kChunk;
  float* vnum = extra + 11 * kChunk;
  float* vfull = extra + 12 * kChunk;
  std::vector<std::uint8_t> flags_v(kChunk), sat_v(kChunk);
  std::uint8_t* __restrict flags = flags_v.data();
  std::uint8_t* __restrict sat = sat_v.data();
  const bool diffuse = plan.diffuse != detail::DiffuseMethod::None;
  const bool points = plan.diffuse == detail::DiffuseMethod::Points;
  const bool specular = plan.specular;
  const float k = p.k, inv_epd = p.inv_epd, rn2 = p.rn2, min_signal = p.min_signal, scale = p.scale;
  Counts counts;
  if (!dark) std::fill(darkrow, darkrow + kChunk, black);

  for (int y = y0; y < y1; ++y) {
    const auto [ax, ay, az, bx, by, bz] = rowRays(p, y);
    for (int x0 = 0; x0 < width; x0 += kChunk) {
      const int n = std::min(kChunk, width - x0);
      if (dark) {
        const std::uint16_t* __restrict dr = dark->ptr<std::uint16_t>(y) + x0;
        for (int i = 0; i < n; ++i) darkrow[i] = static_cast<float>(dr[i]);
      }
      std::fill(sat, sat + n, std::uint8_t{0});
      for (int b = 0; b < nb; ++b)
        toFloat(bufs[static_cast<std::size_t>(b)], sat,
                images[static_cast<std::size_t>(b)]->ptr<std::uint16_t>(y) + x0,
                raws[static_cast<std::size_t>(b)]->ptr<std::uint16_t>(y) + x0, darkrow, maxv, n);
      if (!plan.full_cross.empty()) linComb(fc, plan.full_cross, bufs.data(), n);
      if (diffuse) {
        linComb(dx, plan.diffuse_num[0], bufs.data(), n);
        linComb(dy, plan.diffuse_num[1], bufs.data(), n);
        linComb(dz, plan.diffuse_num[2], bufs.data(), n);
      }
      if (specular) {
        linComb(sf, plan.specular_full, bufs.data(), n);
        linComb(sx, plan.specular_num[0], bufs.data(), n);
        linComb(sy, plan.specular_num[1], bufs.data(), n);
        linComb(sz, plan.specular_num[2], bufs.data(), n);
      }

      // Validity. Noise: variance = value / electrons_per_dn + read noise^2.
      if (points) {
        const float* __restrict b0 = bufs[static_cast<std::size_t>(plan.point_bufs[0])];
        for (int i = 0; i < n; ++i) pmin[i] = b0[i];
        for (std::size_t t = 1; t < plan.point_bufs.size(); ++t) {
          const float* __restrict bt = bufs[static_cast<std::size_t>(plan.point_bufs[t])];
          for (int i = 0; i < n; ++i) pmin[i] = std::min(pmin[i], bt[i]);
        }
        for (int i = 0; i < n; ++i) {
          const float f = pmin[i];
          const float thr = k * std::sqrt(std::max(f, 0.0f) * inv_epd + rn2);
          flags[i] = static_cast<std::uint8_t>(sat[i] | (f <= thr ? kNoSignal : 0));
        }
      } else {
        for (int i = 0; i < n; ++i) {
          const float f = fc[i];
          const float thr = std::max(k * std::sqrt(std::max(f, 0.0f) * inv_epd + rn2), min_signal);
          flags[i] = static_cast<std::uint8_t>(sat[i] | (f <= thr ? kNoSignal : 0));
        }
      }
      if (diffuse)
        for (int i = 0; i < n; ++i) {
          const float l2 = dx[i] * dx[i] + dy[i] * dy[i] + dz[i] * dz[i];
          flags[i] = static_cast<std::uint8_t>(flags[i] | (l2 > 0.0f ? 0 : kZeroVector));
        }
      if (specular)
        for (int i = 0; i < n; ++i) {
          const float s = sf[i];
          const float cross = plan.full_cross.empty() ? 0.0f : fc[i];
          const float thr = k * std::sqrt(std::max(s + 2.0f * cross, 0.0f) * inv_epd + 2.0f * rn2);
          const float l2 = sx[i] * sx[i] + sy[i] * sy[i] + sz[i] * sz[i];
          flags[i] = static_cast<std::uint8_t>(flags[i] | (s < -thr ? kSpecularNegative : 0) |
                                               (l2 > 0.0f ? 0 : kZeroVector));
        }

      std::uint8_t* __restrict mrow = o.mask + static_cast<std::size_t>(y) * o.stride1 + x0;
      for (int i = 0; i < n; ++i) mrow[i] = flags[i] == 0 ? 255 : 0;

      for (int i = 0; i < n; ++i) okf[i] = flags[i] == 0 ? 1.0f : 0.0f;
      // Planar passes (they vectorise), then one interleaving store each.
      if (diffuse) {
        float* __restrict arow = o.ad + static_cast<std::size_t>(y) * o.stride1 + x0;
        float* __restrict lx = dx;
        float* __restrict ly = dy;
        float* __restrict lz = dz;
        const float* __restrict f = points ? nullptr : fc;
        for (int i = 0; i < n; ++i) {
          const float len = std::sqrt(lx[i] * lx[i] + ly[i] * ly[i] + lz[i] * lz[i]);
          const float inv = p.defer_diffuse ? okf[i] : okf[i] / (len + 1e-30f);
          // Gradients: 2 * full cross; point lights: 2 |g| (cross = D / 2).
          arow[i] = okf[i] * 2.0f * scale * (f ? f[i] : len);
          lx[i] *= inv;
          ly[i] *= inv;
          lz[i] *= inv;
        }
        float* __restrict nrow = o.nd + static_cast<std::size_t>(y) * o.stride3 + 3 * static_cast<std::size_t>(x0);
        for (int i = 0; i < n; ++i) {
          nrow[3 * i + 0] = lz[i];
          nrow[3 * i + 1] = ly[i];
          nrow[3 * i + 2] = lx[i];
        }
      }
      if (specular) {
        float* __restrict arow = o.as + static_cast<std::size_t>(y) * o.stride1 + x0;
        float* __restrict qx = sx;
        float* __restrict qy = sy;
        float* __restrict qz = sz;
        const float* __restrict s_full = sf;
        if (p.exponent) {
          linComb(vnum, p.var_num, bufs.data(), n);
          linComb(vfull, p.var_full, bufs.data(), n);
          for (int i = 0; i < n; ++i) {
            vnum[i] = vnum[i] * inv_epd + p.var_num_const;  // tr C
            vfull[i] = vfull[i] * inv_epd + p.var_full_const;  // var S_full
          }
          // Block sums (x0 is a multiple of the block, kChunk too).
          float* __restrict mo = o.moments + static_cast<std::size_t>(y / detail::kExponentBlock) * o.moments_stride;
          for (int i = 0; i < n; ++i) {
            float* __restrict b = mo + 4 * static_cast<std::size_t>((x0 + i) / detail::kExponentBlock);
            b[0] += okf[i] * (qx[i] * qx[i] + qy[i] * qy[i] + qz[i] * qz[i] - vnum[i]);
            b[1] += okf[i] * (s_full[i] * s_full[i] - vfull[i]);
            b[2] += okf[i] * vnum[i];
            b[3] += okf[i];
          }
        }
        if (p.defer_specular) {
          for (int i = 0; i < n; ++i) {
            qx[i] *= okf[i];
            qy[i] *= okf[i];
            qz[i] *= okf[i];
          }
        } else if (p.rays) {
          halfVectorsRays(qx, qy, qz, okf, n, p.rays->ptr<float>(y) + 3 * static_cast<std::size_t>(x0));
        } else {
          halfVectors(qx, qy, qz, okf, n, static_cast<float>(x0), ax, ay, az, bx, by, bz);
        }
        for (int i = 0; i < n; ++i) arow[i] = okf[i] * scale * s_full[i];
        float* __restrict nrow = o.ns + static_cast<std::size_t>(y) * o.stride3 + 3 * static_cast<std::size_t>(x0);
        for (int i = 0; i < n; ++i) {
          nrow[3 * i + 0] = qz[i];
          nrow[3 * i + 1] = qy[i];
          nrow[3 * i + 2] = qx[i];
        }
      }
      for (int i = 0; i < n; ++i) {
        counts.valid += flags[i] == 0;
        counts.no_signal += (flags[i] & kNoSignal) != 0;
        counts.saturated += (flags[i] & kSaturated) != 0;
        counts.specular_negative += (flags[i] & kSpecularNegative) != 0;
      }
    }
  }
  return counts;
}

template <typename F>
void parallelRows(int height, int threads, F&& f) {
  threads = std::clamp(threads, 1, std::max(1, height));
  std::vector<std::thread> pool;
  for (int t = 1; t < threads; ++t)
    pool.emplace_back([&, t] { f(t, height * t / threads, height * (t + 1) / threads); });
  f(0, 0, height / threads);
  for (auto& th : pool) th.join();
}

// The spatial filter of the normals: a Gaussian over the deferred vectors,
// then unit length (diffuse) or the half vector (specular). The vectors are
// zero where the pixel is invalid and carry the albedo as their length, so
// the filter is a signal-weighted mean of directions that invalid pixels and
// the background do not reach; only the direction is kept, so the weights
// need no renormalising. Albedo maps are not filtered.
// The Gaussian is gaussian.h's: direct, cut at 2.5 sigma (OpenCV's default
// for float images is 4 sigma: ~30 % more work for weights below 1 %), and
// through a half-resolution grid from 3 px on.
void finishNormals(cv::Mat& vectors, cv::Mat& scratch, const cv::Mat& mask, double sigma_px, bool half_vector,
                   const Params& p, int threads, const detail::WidthMap* regions = nullptr) {
  // One filtered copy of the vectors per width: none (the vectors
  // themselves), direct into a scratch image, or (wide) the half-resolution
  // grid, expanded row by row below (no full-size intermediate to write and
  // read back). A width per region filters at two widths and blends them per
  // pixel (WidthMap::weightRow).
  struct Filtered {
    const cv::Mat* source = nullptr;
    bool wide = false;
    detail::HalfResGrid grid;
  };
  const bool blend = regions && regions->active();
  cv::Mat scratch_hi;
  Filtered f[2];
  auto prepare = [&](Filtered& out, double sigma, cv::Mat& dst) {
    out.source = &vectors;
    out.wide = sigma >= detail::kWideSigmaPx;
    if (out.wide) {
      detail::halfResGrid(vectors, sigma, threads, out.grid);
    } else if (sigma > 0) {
      detail::gaussianFilter(vectors, dst, sigma, threads);
      out.source = &dst;
    }
  };
  if (blend && regions->lo >= detail::kWideSigmaPx) {
    // Both wide: one decimation, the two widths' Gaussians on the
    // half-resolution grid, blended there (the weight varies over tens of
    // pixels, so blending before the linear expansion is blending after it),
    // then one expansion: the second width costs a quarter-size Gaussian.
    f[0].source = &vectors;
    f[0].wide = true;
    detail::halfResGrid(vectors, regions->hi, threads, f[0].grid);
    cv::Mat lo;
    detail::filterGrid(f[0].grid, regions->lo, threads, lo);
    cv::Mat& hi = f[0].grid.filtered;
    parallelRows(hi.rows, threads, [&](int, int j0, int j1) {
      std::vector<float> weight(static_cast<std::size_t>(vectors.cols));
      for (int j = j0; j < j1; ++j) {
        regions->weightRow(std::min(2 * j, vectors.rows - 1), vectors.cols, weight.data());
        float* h = hi.ptr<float>(j);
        const float* l = lo.ptr<float>(j);
        for (int i = 0; i < hi.cols; ++i) {
          const float w = weight[static_cast<std::size_t>(std::min(2 * i, vectors.cols - 1))];
          for (int c = 0; c < 3; ++c) h[3 * i + c] = l[3 * i + c] + w * (h[3 * i + c] - l[3 * i + c]);
        }
      }
    });
  } else {
    prepare(f[0], blend ? regions->lo : sigma_px, scratch);
    if (blend) prepare(f[1], regions->hi, scratch_hi);
  }
  const bool blend_rows = blend && regions->lo < detail::kWideSigmaPx;
  parallelRows(vectors.rows, threads, [&](int, int y0, int y1) {
    std::vector<float> planes(4 * static_cast<std::size_t>(kChunk));
    float* qx = planes.data();
    float* qy = qx + kChunk;
    float* qz = qy + kChunk;
    float* ok = qz + kChunk;
    const std::size_t row_floats = 3 * static_cast<std::size_t>(vectors.cols);
    std::vector<float> expanded[2], expand_tmp, weight(blend_rows ? static_cast<std::size_t>(vectors.cols) : 0),
        blended(blend_rows ? row_floats : 0);
    for (int k = 0; k < (blend_rows ? 2 : 1); ++k)
      if (f[k].wide) expanded[k].resize(row_floats);
    auto rowOf = [&](int k, int y) -> const float* {
      if (!f[k].wide) return f[k].source->ptr<float>(y);
      detail::expandRow(f[k].grid, y, expanded[k].data(), expand_tmp);
      return expanded[k].data();
    };
    for (int y = y0; y < y1; ++y) {
      const float* in_row = rowOf(0, y);
      if (blend_rows) {
        const float* hi_row = rowOf(1, y);
        regions->weightRow(y, vectors.cols, weight.data());
        for (int x = 0; x < vectors.cols; ++x) {
          const float w = weight[static_cast<std::size_t>(x)];
          for (int c = 0; c < 3; ++c) {
            const std::size_t i = 3 * static_cast<std::size_t>(x) + static_cast<std::size_t>(c);
            blended[i] = in_row[i] + w * (hi_row[i] - in_row[i]);
          }
        }
        in_row = blended.data();
      }
      const RowRays r = rowRays(p, y);
      float* row = vectors.ptr<float>(y);
      const std::uint8_t* m = mask.ptr<std::uint8_t>(y);
      for (int x0 = 0; x0 < vectors.cols; x0 += kChunk) {
        const int n = std::min(kChunk, vectors.cols - x0);
        const float* in = in_row + 3 * static_cast<std::size_t>(x0);
        float* v = row + 3 * static_cast<std::size_t>(x0);
        for (int i = 0; i < n; ++i) {
          qz[i] = in[3 * i + 0];
          qy[i] = in[3 * i + 1];
          qx[i] = in[3 * i + 2];
          ok[i] = m[x0 + i] ? 1.0f : 0.0f;
        }
        if (half_vector && p.rays) {
          halfVectorsRays(qx, qy, qz, ok, n, p.rays->ptr<float>(y) + 3 * static_cast<std::size_t>(x0));
        } else if (half_vector) {
          halfVectors(qx, qy, qz, ok, n, static_cast<float>(x0), r.ax, r.ay, r.az, r.bx, r.by, r.bz);
        } else {
          for (int i = 0; i < n; ++i) {
            const float inv = ok[i] / (std::sqrt(qx[i] * qx[i] + qy[i] * qy[i] + qz[i] * qz[i]) + 1e-30f);
            qx[i] *= inv;
            qy[i] *= inv;
            qz[i] *= inv;
          }
        }
        for (int i = 0; i < n; ++i) {
          v[3 * i + 0] = qz[i];
          v[3 * i + 1] = qy[i];
          v[3 * i + 2] = qx[i];
        }
      }
    }
  });
}

double median(std::vector<float>& v) {
  if (v.empty()) return 0;
  auto mid = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
  std::nth_element(v.begin(), mid, v.end());
  return *mid;
}

// Read noise from the dark frame: the variance of horizontal neighbour
// differences / 2, over differences within 5 sigma of a first, robust
// estimate (1.4826 MAD), so hot pixels do not count. The MAD alone is not
// enough: on integer DN it is quantised (at 2.65 DN it said 3.1, and the
// normal filter's risk estimate then saw 6 % more noise than there was).
double darkNoise(const cv::Mat& dark) {
  std::vector<float> d;
  d.reserve(static_cast<std::size_t>(dark.rows / 8 + 1) * static_cast<std::size_t>(dark.cols));
  for (int y = 0; y < dark.rows; y += 8) {
    const std::uint16_t* r = dark.ptr<std::uint16_t>(y);
    for (int x = 0; x + 1 < dark.cols; x += 2) d.push_back(static_cast<float>(r[x + 1]) - static_cast<float>(r[x]));
  }
  std::vector<float> a(d.size());
  for (std::size_t i = 0; i < d.size(); ++i) a[i] = std::abs(d[i]);
  const double robust = 1.4826 * median(a);
  const double cut = 5 * robust + 1;  // + 1 DN: a MAD of 0 on a nearly noiseless frame keeps its +-1 steps
  double sum = 0;
  std::size_t n = 0;
  for (float v : d)
    if (std::abs(v) <= cut) {
      sum += static_cast<double>(v) * v;
      ++n;
    }
  return n ? std::sqrt(sum / static_cast<double>(n) / 2.0) : 0.0;
}

// Ambient when there is no dark shot: the common level of background pixels
// (below min_signal in every shot used), which in a light stage see only the
// stray light every shot shares. 0 when too little background is seen.
double estimateAmbient(const std::vector<const cv::Mat*>& images, double black, double min_signal_dn,
                       std::size_t& samples) {
  std::vector<float> levels;
  const cv::Mat& first = *images.front();
  for (int y = 0; y < first.rows; y += 4)
    for (int x = 0; x < first.cols; x += 4) {
      double mx = -1e30, sum = 0;
      for (const cv::Mat* m : images) {
        const double v = m->ptr<std::uint16_t>(y)[x] - black;
        mx = std::max(mx, v);
        sum += v;
      }
      if (mx < min_signal_dn) levels.push_back(static_cast<float>(sum / static_cast<double>(images.size())));
    }
  samples = levels.size();
  const std::size_t total = static_cast<std::size_t>((first.rows + 3) / 4) * static_cast<std::size_t>((first.cols + 3) / 4);
  if (levels.size() < 256 || levels.size() * 100 < total) return 0;
  return std::max(0.0, median(levels));
}

// Motion: per complement pair, block residuals (L+ + L-) - L_full over fully
// valid 4x4 blocks; score = mean |res - median(res)| / mean L_full (the
// median removes a constant offset such as ambient light counted twice).
json motionScores(const Plan& plan, const std::vector<ShotFrame>& shots, const cv::Mat& mask, const cv::Mat* dark,
                  double offset, int threads, double threshold, double& overall, bool& any) {
  json out = json::object();
  overall = 0;
  any = false;
  const int bw = mask.cols / kMotionBlock, bh = mask.rows / kMotionBlock;
  for (const auto& m : plan.motion) {
    const cv::Mat& P = shots[static_cast<std::size_t>(m.plus)].image;
    const cv::Mat& M = shots[static_cast<std::size_t>(m.minus)].image;
    const cv::Mat& F = shots[static_cast<std::size_t>(m.full)].image;
    std::vector<std::vector<float>> res(static_cast<std::size_t>(threads)), full(static_cast<std::size_t>(threads));
    const int off = static_cast<int>(std::lround(offset));
    parallelRows(bh, threads, [&](int t, int by0, int by1) {
      auto& r = res[static_cast<std::size_t>(t)];
      auto& f = full[static_cast<std::size_t>(t)];
      // Integer passes over whole rows into per-column sums of the block's
      // rows (they vectorise), then the columns summed per block: the same
      // integer sums as per-pixel accumulation into blocks, several times faster.
      const int xw = bw * kMotionBlock;
      std::vector<std::int32_t> col_r(static_cast<std::size_t>(xw)), col_f(static_cast<std::size_t>(xw)),
          col_m(static_cast<std::size_t>(xw)), acc_r(static_cast<std::size_t>(bw)), acc_f(static_cast<std::size_t>(bw)),
          acc_m(static_cast<std::size_t>(bw));
      for (int by = by0; by < by1; ++by) {
        std::fill(col_r.begin(), col_r.end(), 0);
        std::fill(col_f.begin(), col_f.end(), 0);
        std::fill(col_m.begin(), col_m.end(), 0);
        for (int yy = by * kMotionBlock; yy < (by + 1) * kMotionBlock; ++yy) {
          const std::uint8_t* __restrict mr = mask.ptr<std::uint8_t>(yy);
          const std::uint16_t *__restrict pr = P.ptr<std::uint16_t>(yy), *__restrict nr = M.ptr<std::uint16_t>(yy),
                                         *__restrict fr = F.ptr<std::uint16_t>(yy);
          const std::uint16_t* __restrict dr = dark ? dark->ptr<std::uint16_t>(yy) : nullptr;
          std::int32_t *__restrict cr = col_r.data(), *__restrict cf = col_f.data(), *__restrict cm = col_m.data();
          for (int x = 0; x < xw; ++x) {
            const std::int32_t d = dr ? dr[x] : off;  // loop-invariant test: unswitched at -O3
            cr[x] += pr[x] + nr[x] - fr[x] - d;
            cf[x] += fr[x] - d;
            cm[x] += mr[x] != 0;
          }
        }
        for (int bx = 0; bx < bw; ++bx) {
          const std::size_t x = static_cast<std::size_t>(bx) * kMotionBlock;
          acc_r[static_cast<std::size_t>(bx)] = col_r[x] + col_r[x + 1] + col_r[x + 2] + col_r[x + 3];
          acc_f[static_cast<std::size_t>(bx)] = col_f[x] + col_f[x + 1] + col_f[x + 2] + col_f[x + 3];
          acc_m[static_cast<std::size_t>(bx)] = col_m[x] + col_m[x + 1] + col_m[x + 2] + col_m[x + 3];
        }
        for (int bx = 0; bx < bw; ++bx) {
          if (acc_m[static_cast<std::size_t>(bx)] != kMotionBlock * kMotionBlock) continue;
          r.push_back(static_cast<float>(acc_r[static_cast<std::size_t>(bx)]));
          f.push_back(static_cast<float>(acc_f[static_cast<std::size_t>(bx)]));
        }
      }
    });
    std::vector<float> r, f;
    for (int t = 0; t < threads; ++t) {
      r.insert(r.end(), res[static_cast<std::size_t>(t)].begin(), res[static_cast<std::size_t>(t)].end());
      f.insert(f.end(), full[static_cast<std::size_t>(t)].begin(), full[static_cast<std::size_t>(t)].end());
    }
    const std::string key = std::string(1, "xyz"[m.axis]) + "/" + toString(m.polarization);
    if (r.empty()) {
      out[key] = nullptr;
      continue;
    }
    double sum_f = 0;
    for (float v : f) sum_f += v;
    std::vector<float> tmp = r;
    const double med = median(tmp);
    double dev = 0;
    for (float v : r) dev += std::abs(v - med);
    const double score = sum_f > 0 ? dev / sum_f : 0;
    out[key] = score;
    overall = std::max(overall, score);
    any = true;
  }
  (void)threshold;
  return out;
}

}  // namespace

Result<CameraMaps> reconstructCamera(const CameraInfo& cam, const std::vector<ShotFrame>& shots,
                                     const std::vector<Vec3>& leds, const ReconOptions& opt) {
  CameraMaps maps;
  if (Status st = reconstructCameraInto(cam, shots, leds, opt, maps); !st) return std::move(st).error();
  return maps;
}

Status reconstructCameraInto(const CameraInfo& cam, const std::vector<ShotFrame>& shots,
                             const std::vector<Vec3>& leds, const ReconOptions& opt, CameraMaps& maps) {
  return detail::reconstructCameraStaged(cam, shots, leds, opt, maps, {});
}

Status detail::reconstructCameraStaged(const CameraInfo& cam, const std::vector<ShotFrame>& shots,
                                       const std::vector<Vec3>& leds, const ReconOptions& opt, CameraMaps& maps,
                                       const std::function<void(MapsReady)>& ready) {
  const double t0 = nowMs();
  if (shots.empty()) return paramError("shots", "no_shots", "camera " + cam.id + ": no shots to reconstruct");
  for (const ShotFrame& s : shots) {
    if (s.image.type() != CV_16UC1)
      return paramError("frames", "bad_image", s.file + ": not a 1-channel 16-bit image");
    if (s.image.cols != cam.width || s.image.rows != cam.height)
      return paramError("frames", "size_mismatch",
                        "sizes differ: " + s.file + " is " + std::to_string(s.image.cols) + "x" +
                            std::to_string(s.image.rows) + ", camera " + cam.id + " is " +
                            std::to_string(cam.width) + "x" + std::to_string(cam.height));
  }
  auto planned = detail::makePlan(shots, leds);
  if (!planned) return std::move(planned).error();
  const Plan& plan = planned.value();

  const int bits = std::clamp(cam.bit_depth, 1, 16);
  const std::uint16_t maxv = static_cast<std::uint16_t>((1u << bits) - 1u);
  const double full_scale = maxv;
  const cv::Mat* dark = plan.dark >= 0 ? &shots[static_cast<std::size_t>(plan.dark)].image : nullptr;
  const cv::Mat* raw_dark = dark;
  std::vector<const cv::Mat*> images, raws;
  for (int s : plan.bufs) images.push_back(&shots[static_cast<std::size_t>(s)].image);
  raws = images;
  // Optional pre-filter (linear, so it commutes with dark subtraction and the
  // linear combinations); saturation is still read from the raw frames.
  std::vector<cv::Mat> smoothed;
  cv::Mat dark_smoothed;
  if (opt.smooth_sigma_px > 0) {
    smoothed.resize(images.size());
    std::atomic<std::size_t> next{0};
    parallelRows(std::max(1, opt.threads), std::max(1, opt.threads), [&](int, int, int) {
      for (std::size_t i; (i = next.fetch_add(1)) < images.size();)
        cv::GaussianBlur(*images[i], smoothed[i], cv::Size(0, 0), opt.smooth_sigma_px);
    });
    for (std::size_t i = 0; i < images.size(); ++i) images[i] = &smoothed[i];
    if (dark) {
      cv::GaussianBlur(*dark, dark_smoothed, cv::Size(0, 0), opt.smooth_sigma_px);
      dark = &dark_smoothed;
    }
  }

  Params p;
  p.k = static_cast<float>(opt.noise_k);
  p.inv_epd = static_cast<float>(opt.electrons_per_dn > 0 ? 1.0 / opt.electrons_per_dn : 0.0);
  double rn = opt.read_noise_dn;
  std::string noise_source = "options.read_noise_dn";
  if (dark) {
    rn = darkNoise(*raw_dark);
    noise_source = "dark frame";
  }
  // A dark-subtracted value carries the dark frame's noise too.
  p.rn2 = static_cast<float>(rn * rn * (dark ? 2.0 : 1.0));
  p.min_signal = static_cast<float>(opt.min_signal * (full_scale - cam.black_level));
  p.scale = static_cast<float>(1.0 / full_scale);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) p.rt[r * 3 + c] = cam.rotation[static_cast<std::size_t>(c * 3 + r)];
  p.fx = cam.fx;
  p.fy = cam.fy;
  p.cx = cam.cx;
  p.cy = cam.cy;
  cv::Mat rays;
  if (plan.specular && std::any_of(cam.distortion.begin(), cam.distortion.end(), [](double d) { return d != 0; })) {
    const cv::Mat grid = undistortedGrid(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.distortion);
    rays.create(cam.height, cam.width, CV_32FC3);
    for (int y = 0; y < cam.height; ++y) {
      const auto* g = grid.ptr<cv::Vec2f>(y);
      auto* r = rays.ptr<cv::Vec3f>(y);
      for (int x = 0; x < cam.width; ++x)
        for (int a = 0; a < 3; ++a)
          r[x][a] = static_cast<float>(p.rt[a * 3] * g[x][0] + p.rt[a * 3 + 1] * g[x][1] + p.rt[a * 3 + 2]);
    }
    p.rays = &rays;
  }
  // Unset widths are chosen from the data (adaptive_filter.h), which needs
  // the unnormalised vectors too. A pre-filter of the shots makes the noise
  // correlated between pixels, which the risk estimate does not model: then
  // the fixed widths of before the estimate (1.0 / 1.5 px) apply.
  const bool prefiltered = opt.smooth_sigma_px > 0;
  const std::optional<double> fixed_d =
      opt.diffuse_normal_sigma_px ? opt.diffuse_normal_sigma_px : (prefiltered ? std::optional(1.0) : std::nullopt);
  const std::optional<double> fixed_s =
      opt.specular_normal_sigma_px ? opt.specular_normal_sigma_px : (prefiltered ? std::optional(1.5) : std::nullopt);
  p.defer_diffuse = !fixed_d || *fixed_d > 0;
  p.defer_specular = !fixed_s || *fixed_s > 0;

  // The exponent's noise terms: var(sum_k c_k (I_k - D)) = sum_k c_k^2 var_k
  // + (sum_k c_k)^2 var_D, var_k = value_k / electrons_per_dn + read_var.
  const bool want_exponent = plan.specular && opt.specular_exponent;
  auto perBuffer = [&](const Lin& lin) {
    std::vector<double> c(plan.bufs.size(), 0.0);
    for (const auto& t : lin) c[static_cast<std::size_t>(t.buf)] += t.c;
    return c;
  };
  double var_num_read = 0, var_num_dark = 0, var_full_read = 0, var_full_dark = 0;
  if (want_exponent) {
    std::vector<double> d(plan.bufs.size(), 0.0);
    for (const Lin& lin : plan.specular_num) {
      const std::vector<double> c = perBuffer(lin);
      double sum = 0;
      for (std::size_t k = 0; k < c.size(); ++k) {
        d[k] += c[k] * c[k];
        sum += c[k];
      }
      var_num_dark += sum * sum;
    }
    for (std::size_t k = 0; k < d.size(); ++k) {
      if (d[k] != 0) p.var_num.push_back({static_cast<int>(k), static_cast<float>(d[k])});
      var_num_read += d[k];
    }
    const std::vector<double> cf = perBuffer(plan.specular_full);
    double sum = 0;
    for (std::size_t k = 0; k < cf.size(); ++k) {
      if (cf[k] != 0) p.var_full.push_back({static_cast<int>(k), static_cast<float>(cf[k] * cf[k])});
      var_full_read += cf[k] * cf[k];
      sum += cf[k];
    }
    var_full_dark = sum * sum;
    p.exponent = true;
  }

  double ambient = 0;
  std::string ambient_source = "dark frame";
  std::size_t ambient_samples = 0;
  if (!dark) {
    ambient = estimateAmbient(images, cam.black_level, p.min_signal, ambient_samples);
    ambient_source = ambient_samples ? "background pixels" : "none (no background seen)";
    // Values are measured above black + ambient, but the ambient photons are
    // noise in every shot (a dark frame's measured noise already holds them).
    p.rn2 += static_cast<float>(ambient) * p.inv_epd;
  }

  const bool diffuse = plan.diffuse != detail::DiffuseMethod::None;
  const int w = cam.width, h = cam.height;
  maps.mask.create(h, w, CV_8UC1);
  // create() keeps buffers of the right size: a caller that reuses its
  // CameraMaps skips the page faults of ~33 bytes per pixel of fresh memory.
  if (diffuse) {
    maps.normal_diffuse.create(h, w, CV_32FC3);
    maps.albedo_diffuse.create(h, w, CV_32FC1);
  } else {
    maps.normal_diffuse.release();
    maps.albedo_diffuse.release();
  }
  if (plan.specular) {
    maps.normal_specular.create(h, w, CV_32FC3);
    maps.albedo_specular.create(h, w, CV_32FC1);
  } else {
    maps.normal_specular.release();
    maps.albedo_specular.release();
  }
  for (const cv::Mat* m : {&maps.normal_diffuse, &maps.albedo_diffuse, &maps.normal_specular,
                           &maps.albedo_specular, &maps.mask})
    detail::adviseHugePages(*m);
  Outputs o;
  o.nd = diffuse ? maps.normal_diffuse.ptr<float>() : nullptr;
  o.ad = diffuse ? maps.albedo_diffuse.ptr<float>() : nullptr;
  o.ns = plan.specular ? maps.normal_specular.ptr<float>() : nullptr;
  o.as = plan.specular ? maps.albedo_specular.ptr<float>() : nullptr;
  o.mask = maps.mask.ptr<std::uint8_t>();
  o.stride3 = 3 * static_cast<std::size_t>(w);
  o.stride1 = static_cast<std::size_t>(w);
  if (p.exponent) {
    const float read_var = dark ? static_cast<float>(rn * rn) : p.rn2;
    const float dark_var = dark ? static_cast<float>(rn * rn) : 0.0f;
    p.var_num_const = static_cast<float>(read_var * var_num_read + dark_var * var_num_dark);
    p.var_full_const = static_cast<float>(read_var * var_full_read + dark_var * var_full_dark);
  }
  // One set of block sums per thread (bands share the blocks at their edges).
  const int threads_used = std::clamp(std::max(1, opt.threads), 1, std::max(1, h));
  const cv::Size blocks((w + detail::kExponentBlock - 1) / detail::kExponentBlock,
                        (h + detail::kExponentBlock - 1) / detail::kExponentBlock);
  std::vector<cv::Mat> block_sums(p.exponent ? static_cast<std::size_t>(threads_used) : 0);
  for (cv::Mat& b : block_sums) b = cv::Mat(blocks, CV_32FC4, cv::Scalar::all(0));

  const int threads = std::max(1, opt.threads);
  std::vector<Counts> counts(static_cast<std::size_t>(threads));
  const float black = static_cast<float>(cam.black_level + ambient);
  parallelRows(h, threads, [&](int t, int y0, int y1) {
    Outputs mine = o;
    if (p.exponent) {
      mine.moments = block_sums[static_cast<std::size_t>(t)].ptr<float>();
      mine.moments_stride = 4 * static_cast<std::size_t>(blocks.width);
    }
    counts[static_cast<std::size_t>(t)] = runBand(plan, images, raws, dark, black, p, mine, w, maxv, y0, y1);
  });
  for (std::size_t t = 1; t < block_sums.size(); ++t) block_sums[0] += block_sums[t];
  // The albedos and the mask are final: a caller may start writing them
  // while the normals are filtered. The exponent needs only the block sums.
  if (ready) ready(detail::MapsReady::Albedos);
  json exponent_info;
  if (p.exponent) {
    exponent_info = detail::estimateExponent(block_sums[0], maps.mask, maps.specular_exponent);
  } else {
    maps.specular_exponent.release();
  }
  if (ready) ready(detail::MapsReady::SpecularExponent);
  const double t_filter = nowMs();
  detail::NoiseModel noise;
  noise.images = &images;
  noise.dark = dark;
  noise.offset = black;
  noise.inv_epd = p.inv_epd;
  noise.read_var = dark ? static_cast<float>(rn * rn) : p.rn2;
  json filters = json::object();
  double width_choice_ms = 0;
  auto filterMap = [&](const char* name, cv::Mat& vectors, const std::array<Lin, 3>& num,
                       const std::optional<double>& fixed, bool half_vector) {
    double sigma = fixed ? *fixed : 0.0;
    if (fixed) {
      filters[name] = {{"method", "fixed"}, {"sigma_px", sigma}};
      if (prefiltered && !(half_vector ? opt.specular_normal_sigma_px : opt.diffuse_normal_sigma_px))
        filters[name]["note"] = "smooth_sigma_px set: noise correlated between pixels, width not estimated";
    } else {
      const double c0 = nowMs();
      detail::WidthChoice c =
          detail::chooseWidth(vectors, maps.mask, num, noise, 6.0, threads, opt.per_region_filter);
      width_choice_ms += nowMs() - c0;
      sigma = c.sigma_px;
      filters[name] = std::move(c.info);
      finishNormals(vectors, maps.filter_scratch, maps.mask, sigma, half_vector, p, threads, &c.regions);
      return sigma;
    }
    finishNormals(vectors, maps.filter_scratch, maps.mask, sigma, half_vector, p, threads);
    return sigma;
  };
  double sigma_d = 0, sigma_s = 0;
  if (diffuse && p.defer_diffuse) sigma_d = filterMap("diffuse", maps.normal_diffuse, plan.diffuse_num, fixed_d, false);
  else if (diffuse) filters["diffuse"] = {{"method", "fixed"}, {"sigma_px", 0}};
  if (ready) ready(detail::MapsReady::DiffuseNormals);
  if (plan.specular && p.defer_specular)
    sigma_s = filterMap("specular", maps.normal_specular, plan.specular_num, fixed_s, true);
  else if (plan.specular) filters["specular"] = {{"method", "fixed"}, {"sigma_px", 0}};
  if (ready) ready(detail::MapsReady::SpecularNormals);
  const double t1 = nowMs();
  Counts c;
  for (const Counts& x : counts) {
    c.valid += x.valid;
    c.no_signal += x.no_signal;
    c.saturated += x.saturated;
    c.specular_negative += x.specular_negative;
  }

  double motion = 0;
  bool have_motion = false;
  json motion_axes = motionScores(plan, shots, maps.mask, raw_dark, cam.black_level + ambient, threads,
                                  opt.motion_retake_threshold, motion, have_motion);
  const double t2 = nowMs();

  const double npx = static_cast<double>(w) * h;
  json metrics = {{"valid_fraction", c.valid / npx},
                  {"no_signal_fraction", c.no_signal / npx},
                  {"saturated_fraction", c.saturated / npx},
                  {"specular_negative_fraction", c.specular_negative / npx}};
  json reasons = json::array();
  if (have_motion) {
    metrics["motion"] = {{"axes", motion_axes}, {"score", motion}};
    if (motion > opt.motion_retake_threshold) {
      char buf[160];
      std::snprintf(buf, sizeof buf, "motion score %.4f above threshold %.4f (subject moved during the burst)",
                    motion, opt.motion_retake_threshold);
      reasons.push_back(buf);
    }
  } else {
    metrics["motion"] = {{"axes", motion_axes}, {"score", nullptr},
                         {"note", "no complement pair with a full-on shot: motion not measurable"}};
  }
  if (c.valid == 0) reasons.push_back("no valid pixel");
  metrics["retake_advised"] = !reasons.empty();
  metrics["reasons"] = reasons;

  maps.info = {{"methods", plan.methods},
               {"skipped", plan.skipped},
               {"unused_shots", plan.unused},
               {"parameters",
                {{"noise_k", opt.noise_k},
                 {"smooth_sigma_px", opt.smooth_sigma_px},
                 {"diffuse_normal_sigma_px", sigma_d},
                 {"specular_normal_sigma_px", sigma_s},
                 {"normal_filters", filters},
                 {"min_signal", opt.min_signal},
                 {"min_signal_dn", p.min_signal},
                 {"electrons_per_dn", opt.electrons_per_dn},
                 {"read_noise_dn", rn},
                 {"read_noise_source", noise_source},
                 {"dark", dark ? json(shots[static_cast<std::size_t>(plan.dark)].file) : json(nullptr)},
                 {"black_level", cam.black_level},
                 {"ambient_dn", ambient},
                 {"ambient_source", ambient_source},
                 {"ambient_samples", ambient_samples},
                 {"albedo_scale", "DN above dark / (2^bit_depth - 1); diffuse x2 (cross = D/2)"},
                 {"motion_retake_threshold", opt.motion_retake_threshold},
                 {"threads", threads}}},
               {"metrics", metrics},
               {"timing", {{"per_pixel_ms", t_filter - t0}, {"normal_filter_ms", t1 - t_filter},
                 {"width_choice_ms", width_choice_ms}, {"motion_ms", t2 - t1}}}};
  if (p.exponent) {
    maps.info["methods"]["specular_exponent"] = exponent_info;
  } else if (plan.specular) {
    maps.info["skipped"]["specular_exponent"] = "turned off (ReconOptions::specular_exponent)";
  } else {
    maps.info["skipped"]["specular_exponent"] = "no specular maps";
  }
  return {};
}

}  // namespace polarig::reconstruction
