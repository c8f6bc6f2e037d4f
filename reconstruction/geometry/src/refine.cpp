// Positions plus normals (Nehab et al. 2005): the linear least squares in
// per-pixel depth, solved with Eigen's conjugate gradient from the stereo
// depth; the normal correction; points, normals and meshes of depth maps.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>

#include <Eigen/IterativeLinearSolvers>
#include <Eigen/SparseCore>
#include <opencv2/imgproc.hpp>

#include "polarig/common/files.h"
#include "polarig/geometry/geometry.h"

namespace polarig::geometry {
namespace {

using nlohmann::json;

double msSince(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t).count();
}

// (z, y, x) channels of a map <-> a vector (x, y, z).
inline cv::Vec3d fromMap(const cv::Vec3f& v) { return {v[2], v[1], v[0]}; }
inline cv::Vec3f toMap(const cv::Vec3d& v) {
  return {static_cast<float>(v[2]), static_cast<float>(v[1]), static_cast<float>(v[0])};
}

// Camera-frame unit normals of a depth map's surface (central differences,
// one-sided at the edges of the valid region), facing the camera; 0 where
// neither difference exists in a direction.
cv::Mat cameraNormals(const cv::Mat& grid, const cv::Mat& depth) {
  cv::Mat n(depth.size(), CV_32FC3, cv::Scalar::all(0));
  auto point = [&](int x, int y) {
    const cv::Vec2f g = grid.at<cv::Vec2f>(y, x);
    const double z = depth.at<float>(y, x);
    return cv::Vec3d(g[0] * z, g[1] * z, z);
  };
  auto ok = [&](int x, int y) { return x >= 0 && y >= 0 && x < depth.cols && y < depth.rows && depth.at<float>(y, x) > 0; };
  for (int y = 0; y < depth.rows; ++y)
    for (int x = 0; x < depth.cols; ++x) {
      if (!ok(x, y)) continue;
      const bool l = ok(x - 1, y), r = ok(x + 1, y), u = ok(x, y - 1), d = ok(x, y + 1);
      if (!(l || r) || !(u || d)) continue;
      const cv::Vec3d dx = (r ? point(x + 1, y) : point(x, y)) - (l ? point(x - 1, y) : point(x, y));
      const cv::Vec3d dy = (d ? point(x, y + 1) : point(x, y)) - (u ? point(x, y - 1) : point(x, y));
      cv::Vec3d c = dy.cross(dx);  // toward the camera (-z) for a surface facing it
      const double len = cv::norm(c);
      if (len <= 0) continue;
      n.at<cv::Vec3f>(y, x) = cv::Vec3f(c * (1.0 / len));
    }
  return n;
}

// A masked Gaussian of a vector field (normalised convolution), renormalised.
// A wide Gaussian runs on an image reduced by about sigma / 3 (area
// averaging), then is interpolated back: what passes it is smooth on that
// scale (19 samples per wavelength 2 pi sigma), and a 40 px Gaussian at full
// size costs seconds per megapixel (329 taps per pass).
cv::Mat smoothDirections(const cv::Mat& v, const cv::Mat& valid, double sigma) {
  cv::Mat w, vw, sv, sw;
  valid.convertTo(w, CV_32F, 1.0 / 255);
  cv::Mat w3;
  cv::merge(std::vector<cv::Mat>{w, w, w}, w3);
  vw = v.mul(w3);
  const int reduce = std::max(1, static_cast<int>(sigma / 3));
  if (reduce > 1) {
    const cv::Size small((v.cols + reduce - 1) / reduce, (v.rows + reduce - 1) / reduce);
    cv::Mat vs, ws;
    cv::resize(vw, vs, small, 0, 0, cv::INTER_AREA);
    cv::resize(w, ws, small, 0, 0, cv::INTER_AREA);
    const double s = sigma / reduce;
    cv::GaussianBlur(vs, vs, cv::Size(0, 0), s, s, cv::BORDER_CONSTANT);
    cv::GaussianBlur(ws, ws, cv::Size(0, 0), s, s, cv::BORDER_CONSTANT);
    cv::resize(vs, sv, v.size(), 0, 0, cv::INTER_LINEAR);
    cv::resize(ws, sw, v.size(), 0, 0, cv::INTER_LINEAR);
  } else {
    cv::GaussianBlur(vw, sv, cv::Size(0, 0), sigma, sigma, cv::BORDER_CONSTANT);
    cv::GaussianBlur(w, sw, cv::Size(0, 0), sigma, sigma, cv::BORDER_CONSTANT);
  }
  for (int y = 0; y < v.rows; ++y)
    for (int x = 0; x < v.cols; ++x) {
      cv::Vec3f& s = sv.at<cv::Vec3f>(y, x);
      const double len = cv::norm(s);
      s = (sw.at<float>(y, x) > 1e-3f && len > 0) ? s * static_cast<float>(1.0 / len) : cv::Vec3f(0, 0, 0);
    }
  return sv;
}

// The rotation taking unit a to unit b, applied to v.
inline cv::Vec3d rotateLike(const cv::Vec3d& a, const cv::Vec3d& b, const cv::Vec3d& v) {
  const cv::Vec3d k = a.cross(b);
  const double s = cv::norm(k), c = a.dot(b);
  if (s < 1e-12) return v;
  const cv::Vec3d u = k * (1.0 / s);
  return v * c + u.cross(v) * s + u * (u.dot(v)) * (1 - c);  // Rodrigues
}


// Sum over neighbour pairs of the tangent residual (n . (z_j r_j - z_i r_i))^2
// of `depth`, for the pairs the system couples (no step over `jump` in `stereo`).
double tangentResidual2(const cv::Mat& grid, const cv::Mat& depth, const cv::Mat& stereo, const cv::Mat& nm,
                        const cv::Mat& valid, double jump) {
  double e = 0;
  for (int y = 0; y < depth.rows; ++y)
    for (int x = 0; x < depth.cols; ++x) {
      if (!valid.at<std::uint8_t>(y, x)) continue;
      const cv::Vec2f gi = grid.at<cv::Vec2f>(y, x);
      const cv::Vec3d ni(nm.at<cv::Vec3f>(y, x));
      for (int dir = 0; dir < 2; ++dir) {
        const int qx = x + (dir == 0), qy = y + (dir == 1);
        if (qx >= depth.cols || qy >= depth.rows || !valid.at<std::uint8_t>(qy, qx)) continue;
        if (std::abs(stereo.at<float>(qy, qx) - stereo.at<float>(y, x)) > jump) continue;
        const cv::Vec2f gj = grid.at<cv::Vec2f>(qy, qx);
        const cv::Vec3d nbar = cv::normalize(ni + cv::Vec3d(nm.at<cv::Vec3f>(qy, qx)));
        const double r = -nbar.dot(cv::Vec3d(gi[0], gi[1], 1)) * depth.at<float>(y, x) +
                         nbar.dot(cv::Vec3d(gj[0], gj[1], 1)) * depth.at<float>(qy, qx);
        e += r * r;
      }
    }
  return e;
}

struct LevelSolve {
  cv::Mat depth;  // CV_32FC1, 0 outside `valid`
  int pixels = 0;
  std::size_t edges = 0, downweighted = 0;
  int iterations = 0;                  // this level's CG iterations (robust rounds included)
  std::vector<int> coarse_iterations;  // each coarser level's, finest first
  double solver_error = 0, build_ms = 0, solve_ms = 0;
  bool finite = true;
};

// One level of the Nehab system: unknowns the `valid` pixels' depths, the
// position weight `wp` per pixel against `stereo`, the normal weight `wn`
// per neighbour pair (normals `nm`, camera frame, rays `grid`); the CG
// starts from `guess` where it is > 0, else from the stereo depth.
// `robust_rounds` Cauchy rounds on the position term follow (RefineOptions).
LevelSolve solveLevel(const cv::Mat& grid, const cv::Mat& stereo, const cv::Mat& nm, const cv::Mat& valid, double wp,
                      double wn, double jump, const cv::Mat& guess, int robust_rounds, const RefineOptions& opt) {
  const int W = stereo.cols, H = stereo.rows;
  LevelSolve ls;
  const auto t2 = std::chrono::steady_clock::now();
  // Unknowns: the valid pixels in raster order.
  std::vector<int> index(static_cast<std::size_t>(W) * static_cast<std::size_t>(H), -1);
  int n = 0;
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x)
      if (valid.at<std::uint8_t>(y, x)) index[static_cast<std::size_t>(y) * W + x] = n++;
  ls.pixels = n;
  // Per unknown: the diagonal and its couplings to the right and lower
  // neighbours (the normal equations of a 4-neighbour stencil are symmetric).
  std::vector<double> diag(static_cast<std::size_t>(n), 0.0), right(static_cast<std::size_t>(n), 0.0),
      down(static_cast<std::size_t>(n), 0.0), rhs(static_cast<std::size_t>(n), 0.0);
  auto ray = [&](int x, int y) {
    const cv::Vec2f g = grid.at<cv::Vec2f>(y, x);
    return cv::Vec3d(g[0], g[1], 1);
  };
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const int i = index[static_cast<std::size_t>(y) * W + x];
      if (i < 0) continue;
      const double zi = stereo.at<float>(y, x);
      diag[static_cast<std::size_t>(i)] += wp;
      rhs[static_cast<std::size_t>(i)] += wp * zi;
      const cv::Vec3d ni(nm.at<cv::Vec3f>(y, x)), ri = ray(x, y);
      for (int dir = 0; dir < 2; ++dir) {
        const int qx = x + (dir == 0), qy = y + (dir == 1);
        if (qx >= W || qy >= H) continue;
        const int j = index[static_cast<std::size_t>(qy) * W + qx];
        if (j < 0) continue;
        const double zj = stereo.at<float>(qy, qx);
        if (std::abs(zj - zi) > jump) continue;
        const cv::Vec3d nbar = cv::normalize(ni + cv::Vec3d(nm.at<cv::Vec3f>(qy, qx)));
        // Tangent P_j - P_i = z_j r_j - z_i r_i orthogonal to the normal.
        const double a = -nbar.dot(ri), b = nbar.dot(ray(qx, qy));
        diag[static_cast<std::size_t>(i)] += wn * a * a;
        diag[static_cast<std::size_t>(j)] += wn * b * b;
        (dir == 0 ? right : down)[static_cast<std::size_t>(i)] += wn * a * b;
        ++ls.edges;
      }
    }
  // Compressed columns (the matrix is symmetric: column i = row i), entries
  // in increasing row order: up, left, self, right, down.
  std::vector<int> outer(static_cast<std::size_t>(n) + 1), inner, diag_at(static_cast<std::size_t>(n), -1);
  std::vector<double> values;
  inner.reserve(static_cast<std::size_t>(n) * 5);
  values.reserve(static_cast<std::size_t>(n) * 5);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const int i = index[static_cast<std::size_t>(y) * W + x];
      if (i < 0) continue;
      outer[static_cast<std::size_t>(i)] = static_cast<int>(inner.size());
      auto add = [&](int j, double v) {
        if (j >= 0 && v != 0) inner.push_back(j), values.push_back(v);
      };
      diag_at[static_cast<std::size_t>(i)] = static_cast<int>(values.size());  // the next add is the diagonal
      if (y > 0) {
        const int u = index[static_cast<std::size_t>(y - 1) * W + x];
        if (u >= 0) add(u, down[static_cast<std::size_t>(u)]);
      }
      if (x > 0) {
        const int l = index[static_cast<std::size_t>(y) * W + x - 1];
        if (l >= 0) add(l, right[static_cast<std::size_t>(l)]);
      }
      add(i, diag[static_cast<std::size_t>(i)]);
      if (x + 1 < W) add(index[static_cast<std::size_t>(y) * W + x + 1], right[static_cast<std::size_t>(i)]);
      if (y + 1 < H) add(index[static_cast<std::size_t>(y + 1) * W + x], down[static_cast<std::size_t>(i)]);
    }
  outer[static_cast<std::size_t>(n)] = static_cast<int>(inner.size());
  // The matrix is symmetric, so its compressed columns read as compressed
  // rows too: row-major is what Eigen's sparse-times-vector product runs
  // in parallel (OpenMP) inside the conjugate gradient with Lower|Upper.
  const Eigen::Map<const Eigen::SparseMatrix<double, Eigen::RowMajor>> A(
      n, n, static_cast<Eigen::Index>(values.size()), outer.data(), inner.data(), values.data());
  Eigen::Map<Eigen::VectorXd> b(rhs.data(), n);
  Eigen::VectorXd z0(n), zs(n);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const int i = index[static_cast<std::size_t>(y) * W + x];
      if (i < 0) continue;
      z0(i) = stereo.at<float>(y, x);
      const float gz = guess.empty() ? 0.0f : guess.at<float>(y, x);
      zs(i) = gz > 0 ? gz : z0(i);
    }
  std::vector<double> pos_w(static_cast<std::size_t>(n), wp);  // each pixel's position weight
  ls.build_ms = msSince(t2);

  const auto t3 = std::chrono::steady_clock::now();
#ifdef POLARIG_OPENMP
  Eigen::setNbThreads(std::max(1, opt.threads));
#endif
  Eigen::ConjugateGradient<Eigen::SparseMatrix<double, Eigen::RowMajor>, Eigen::Lower | Eigen::Upper> cg;
  cg.setMaxIterations(opt.max_iterations);
  // Eigen stops at |r| <= tol |b|. The smoothest modes' eigenvalues are
  // about wp (the normal term does not see them), so |r| <= wp e sqrt(n)
  // bounds their RMS depth error by e = tolerance_um; every other mode's
  // error is smaller still. |b| holds the absolute depth (metres), so a
  // relative tolerance would ask for nanometres.
  const double bnorm = b.norm();
  cg.setTolerance(bnorm > 0 ? std::min(1e-2, wp * opt.tolerance_um * 1e-6 * std::sqrt(static_cast<double>(n)) / bnorm)
                            : 1e-7);
  cg.compute(A);
  Eigen::VectorXd z = cg.solveWithGuess(b, zs);
  ls.iterations = static_cast<int>(cg.iterations());
  // Robust rounds: Cauchy weights on the position term from the distance
  // between each stereo depth and the solved surface, solved again from it.
  const double c = opt.robust_mm * 1e-3;
  for (int round = 0; round < robust_rounds && c > 0 && z.allFinite(); ++round) {
    ls.downweighted = 0;
    for (int i = 0; i < n; ++i) {
      const double r = (z(i) - z0(i)) / c;
      const double w = wp / (1 + r * r);
      ls.downweighted += r * r > 1;
      const std::size_t k = static_cast<std::size_t>(diag_at[static_cast<std::size_t>(i)]);
      values[k] += w - pos_w[static_cast<std::size_t>(i)];
      b(i) += (w - pos_w[static_cast<std::size_t>(i)]) * z0(i);
      pos_w[static_cast<std::size_t>(i)] = w;
    }
    cg.compute(A);
    z = cg.solveWithGuess(b, z);
    ls.iterations += static_cast<int>(cg.iterations());
  }
  ls.solve_ms = msSince(t3);
  ls.solver_error = cg.error();
  ls.finite = z.allFinite();
  ls.depth = cv::Mat(stereo.size(), CV_32FC1, cv::Scalar(0));
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const int i = index[static_cast<std::size_t>(y) * W + x];
      if (i >= 0) ls.depth.at<float>(y, x) = static_cast<float>(z(i));
    }
  return ls;
}

// Coarse to fine: the problem on 2x2 blocks (mean depth and normal of the
// block's valid pixels, a camera of half the focal length whose pixel
// centres are the blocks' centres) is solved first, recursively, and its
// solution interpolated as this level's warm start. The coarse position
// weight is 4 wp per pixel (the same weight per area of surface; the normal
// term's per-area weight is unchanged by the block size), so its solution
// has the low band of the fine one. The robust rounds run at full size only.
LevelSolve solvePyramid(const CameraModel& cam, const cv::Mat& grid, const cv::Mat& stereo, const cv::Mat& nm,
                        const cv::Mat& valid, double wp, double wn, double jump, const RefineOptions& opt,
                        int level) {
  const int W = stereo.cols, H = stereo.rows;
  cv::Mat guess;
  std::vector<int> coarse_its;
  double coarse_build = 0, coarse_solve = 0;
  constexpr int kMinCoarsePixels = 20000;  // below this a level's CG is cheap: no coarser start
  if (level < opt.coarse_levels && cv::countNonZero(valid) >= kMinCoarsePixels && W >= 8 && H >= 8) {
    CameraModel c2 = cam;
    c2.width = (W + 1) / 2, c2.height = (H + 1) / 2;
    c2.fx = cam.fx / 2, c2.fy = cam.fy / 2;
    c2.cx = (cam.cx - 0.5) / 2, c2.cy = (cam.cy - 0.5) / 2;  // fine (2X + 0.5) is coarse X
    cv::Mat s2(c2.height, c2.width, CV_32FC1, cv::Scalar(0)), n2(c2.height, c2.width, CV_32FC3, cv::Scalar::all(0));
    cv::Mat v2(c2.height, c2.width, CV_8UC1, cv::Scalar(0));
    for (int Y = 0; Y < c2.height; ++Y)
      for (int X = 0; X < c2.width; ++X) {
        double zsum = 0;
        cv::Vec3f nsum(0, 0, 0);
        int k = 0;
        for (int dy = 0; dy < 2; ++dy)
          for (int dx = 0; dx < 2; ++dx) {
            const int x = 2 * X + dx, y = 2 * Y + dy;
            if (x >= W || y >= H || !valid.at<std::uint8_t>(y, x)) continue;
            zsum += stereo.at<float>(y, x);
            nsum += nm.at<cv::Vec3f>(y, x);
            ++k;
          }
        if (k == 0 || cv::norm(nsum) < 1e-6) continue;
        s2.at<float>(Y, X) = static_cast<float>(zsum / k);
        n2.at<cv::Vec3f>(Y, X) = nsum * static_cast<float>(1.0 / cv::norm(nsum));
        v2.at<std::uint8_t>(Y, X) = 255;
      }
    RefineOptions o2 = opt;
    LevelSolve cs = solvePyramid(c2, undistortedGrid(c2), s2, n2, v2, 4 * wp, wn, 2 * jump, o2, level + 1);
    if (cs.finite) {
      // Bilinear from the valid coarse neighbours: fine x sits at coarse (x - 0.5) / 2.
      guess = cv::Mat(H, W, CV_32FC1, cv::Scalar(0));
      for (int y = 0; y < H; ++y)
        for (int x = 0; x < W; ++x) {
          if (!valid.at<std::uint8_t>(y, x)) continue;
          const double u = (x - 0.5) / 2, v = (y - 0.5) / 2;
          const int u0 = static_cast<int>(std::floor(u)), v0 = static_cast<int>(std::floor(v));
          double sw = 0, sz = 0;
          for (int j = 0; j < 2; ++j)
            for (int i = 0; i < 2; ++i) {
              const int X = u0 + i, Y = v0 + j;
              if (X < 0 || Y < 0 || X >= c2.width || Y >= c2.height) continue;
              const float zc = cs.depth.at<float>(Y, X);
              if (!(zc > 0)) continue;
              const double w = (i ? u - u0 : 1 - (u - u0)) * (j ? v - v0 : 1 - (v - v0));
              sw += w, sz += w * zc;
            }
          if (sw > 1e-6) guess.at<float>(y, x) = static_cast<float>(sz / sw);
        }
      coarse_its.push_back(cs.iterations);
      coarse_its.insert(coarse_its.end(), cs.coarse_iterations.begin(), cs.coarse_iterations.end());
      coarse_build = cs.build_ms, coarse_solve = cs.solve_ms;
    }
  }
  LevelSolve ls = solveLevel(grid, stereo, nm, valid, wp, wn, jump, guess, level == 0 ? opt.robust_rounds : 0, opt);
  ls.coarse_iterations = std::move(coarse_its);
  ls.build_ms += coarse_build, ls.solve_ms += coarse_solve;
  return ls;
}
}  // namespace

cv::Mat positionsFromDepth(const CameraModel& cam, const cv::Mat& depth) {
  const cv::Mat grid = undistortedGrid(cam);
  cv::Mat p(depth.size(), CV_32FC3, cv::Scalar::all(0));
  const cv::Matx33d Rt = cam.R.t();
  for (int y = 0; y < depth.rows; ++y)
    for (int x = 0; x < depth.cols; ++x) {
      const double z = depth.at<float>(y, x);
      if (!(z > 0)) continue;
      const cv::Vec2f g = grid.at<cv::Vec2f>(y, x);
      p.at<cv::Vec3f>(y, x) = toMap(Rt * (cv::Vec3d(g[0] * z, g[1] * z, z) - cam.t));
    }
  return p;
}

cv::Mat normalsFromDepth(const CameraModel& cam, const cv::Mat& depth) {
  const cv::Mat nc = cameraNormals(undistortedGrid(cam), depth);
  cv::Mat n(depth.size(), CV_32FC3, cv::Scalar::all(0));
  const cv::Matx33d Rt = cam.R.t();
  for (int y = 0; y < depth.rows; ++y)
    for (int x = 0; x < depth.cols; ++x) {
      const cv::Vec3f c = nc.at<cv::Vec3f>(y, x);
      if (c[0] == 0 && c[1] == 0 && c[2] == 0) continue;
      n.at<cv::Vec3f>(y, x) = toMap(Rt * cv::Vec3d(c[0], c[1], c[2]));
    }
  return n;
}

Result<RefineResult> refineDepth(const CameraModel& cam, const cv::Mat& stereo, const cv::Mat& normals,
                                 const RefineOptions& opt) {
  const auto t0 = std::chrono::steady_clock::now();
  if (stereo.size() != cv::Size(cam.width, cam.height) || normals.size() != stereo.size() ||
      stereo.type() != CV_32FC1 || normals.type() != CV_32FC3)
    return paramError("refine", "size_mismatch", "camera " + cam.id + ": depth and normal maps differ in size or type");
  if (!(opt.lambda > 0 && opt.lambda <= 1)) return paramError("lambda", "bad_value", "lambda must be in (0, 1]");
  const int W = stereo.cols, H = stereo.rows;
  const cv::Mat grid = undistortedGrid(cam);

  // Measured normals in the camera frame; valid where depth and normal exist.
  cv::Mat nm(stereo.size(), CV_32FC3, cv::Scalar::all(0));
  cv::Mat valid(stereo.size(), CV_8UC1, cv::Scalar(0));
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const cv::Vec3d n = fromMap(normals.at<cv::Vec3f>(y, x));
      if (!(stereo.at<float>(y, x) > 0) || cv::norm(n) < 0.5) continue;
      nm.at<cv::Vec3f>(y, x) = cv::Vec3f(cam.R * n);
      valid.at<std::uint8_t>(y, x) = 255;
    }
  std::vector<double> zs;
  for (int y = 0; y < H; y += 4)
    for (int x = 0; x < W; x += 4)
      if (valid.at<std::uint8_t>(y, x)) zs.push_back(stereo.at<float>(y, x));
  if (zs.empty()) return paramError("refine", "no_valid_pixels", "camera " + cam.id + ": no pixel has depth and normal");
  std::nth_element(zs.begin(), zs.begin() + static_cast<std::ptrdiff_t>(zs.size() / 2), zs.end());
  const double footprint = zs[zs.size() / 2] / std::sqrt(cam.fx * cam.fy);  // metres per pixel on the subject
  json info;
  info["lambda"] = opt.lambda;
  info["footprint_mm"] = footprint * 1e3;

  // Normal correction (Nehab et al. 2005, section 4): the measured normals'
  // low band replaced by the stereo surface's (low-pass both, rotate each
  // measured normal by the rotation between the two smoothed fields).
  const auto t1 = std::chrono::steady_clock::now();
  if (opt.normal_lowpass_mm > 0) {
    // sigma = L / (2 pi): the band of wavelength L passes at exp(-1/2) = 61 %.
    const double sigma_px = std::max(0.5, opt.normal_lowpass_mm * 1e-3 / (2 * M_PI) / footprint);
    const cv::Mat ng = cameraNormals(grid, stereo);
    cv::Mat ng_valid = valid.clone();
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < W; ++x)
        if (ng.at<cv::Vec3f>(y, x) == cv::Vec3f(0, 0, 0)) ng_valid.at<std::uint8_t>(y, x) = 0;
    const cv::Mat sm = smoothDirections(nm, valid, sigma_px), sg = smoothDirections(ng, ng_valid, sigma_px);
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < W; ++x) {
        if (!valid.at<std::uint8_t>(y, x)) continue;
        const cv::Vec3f a = sm.at<cv::Vec3f>(y, x), b = sg.at<cv::Vec3f>(y, x);
        if (a == cv::Vec3f(0, 0, 0) || b == cv::Vec3f(0, 0, 0)) continue;
        const cv::Vec3d r = rotateLike(cv::Vec3d(a), cv::Vec3d(b), cv::Vec3d(nm.at<cv::Vec3f>(y, x)));
        nm.at<cv::Vec3f>(y, x) = cv::Vec3f(cv::normalize(r));
      }
    info["normal_correction_sigma_px"] = sigma_px;
  }
  const double t_correct = msSince(t1);

  // The system, solved coarse to fine: each coarser level's solution is the
  // next finer level's warm start (the CG's slow modes are the smooth ones).
  const double wp = opt.lambda, wn = 1 - opt.lambda;
  // A depth step of more than this between neighbours is an occlusion edge: no tangent across it.
  const double jump = 20 * footprint;
  const LevelSolve ls = solvePyramid(cam, grid, stereo, nm, valid, wp, wn, jump, opt, 0);
  if (!ls.finite) return makeError(ErrorCode::Internal, "solver_failed", "camera " + cam.id + ": refinement diverged");
  const double t_build = ls.build_ms, t_solve = ls.solve_ms;

  RefineResult out;
  out.depth = ls.depth;
  const auto t4 = std::chrono::steady_clock::now();
  out.normal = normalsFromDepth(cam, out.depth);
  out.mask = valid.clone();
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x)
      if (out.normal.at<cv::Vec3f>(y, x) == cv::Vec3f(0, 0, 0)) out.mask.at<std::uint8_t>(y, x) = 0;
  const int n = ls.pixels;
  const std::size_t edges = ls.edges;
  double dp = 0;
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x)
      if (valid.at<std::uint8_t>(y, x)) {
        const double d = out.depth.at<float>(y, x) - stereo.at<float>(y, x);
        dp += d * d;
      }
  const double en0 = tangentResidual2(grid, stereo, stereo, nm, valid, jump);
  const double en1 = tangentResidual2(grid, out.depth, stereo, nm, valid, jump);
  info["pixels"] = n;
  info["edges"] = edges;
  info["iterations"] = ls.iterations;  // at full resolution (robust rounds included)
  info["coarse_iterations"] = ls.coarse_iterations;  // per coarser level, finest first
  info["robust_rounds"] = opt.robust_rounds;
  info["robust_downweighted"] = ls.downweighted;  // pixels further than robust_mm from the surface
  info["solver_error"] = ls.solver_error;
  info["change_from_stereo_rms_mm"] = 1e3 * std::sqrt(dp / std::max(1, n));
  info["tangent_residual_rms_mm"] = {{"stereo", 1e3 * std::sqrt(en0 / std::max<std::size_t>(1, edges))},
                                     {"refined", 1e3 * std::sqrt(en1 / std::max<std::size_t>(1, edges))}};
  info["timing_ms"] = {{"normal_correction", t_correct}, {"build", t_build}, {"solve", t_solve},
                       {"normals", msSince(t4)}, {"total", msSince(t0)}};
  out.info = std::move(info);
  return out;
}

Result<MeshStats> writeMeshPly(const std::filesystem::path& file, const CameraModel& cam, const cv::Mat& depth,
                               const cv::Mat& normal, const cv::Mat& albedo, double max_jump_m) {
  const int W = depth.cols, H = depth.rows;
  const cv::Mat pos = positionsFromDepth(cam, depth);
  std::vector<int> index(static_cast<std::size_t>(W) * static_cast<std::size_t>(H), -1);
  MeshStats st;
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x)
      if (depth.at<float>(y, x) > 0 && normal.at<cv::Vec3f>(y, x) != cv::Vec3f(0, 0, 0))
        index[static_cast<std::size_t>(y) * W + x] = static_cast<int>(st.vertices++);
  // Albedo shown with sRGB's gamma, scaled so the 99th percentile is white.
  std::vector<float> av;
  for (int y = 0; y < H; y += 4)
    for (int x = 0; x < W; x += 4)
      if (index[static_cast<std::size_t>(y) * W + x] >= 0 && !albedo.empty()) av.push_back(albedo.at<float>(y, x));
  double top = 1;
  if (!av.empty()) {
    auto it = av.begin() + static_cast<std::ptrdiff_t>(av.size() * 99 / 100);
    std::nth_element(av.begin(), it, av.end());
    top = std::max(1e-6, static_cast<double>(*it));
  }
  // Faces first (to count them), then one buffer: header, vertices, faces.
  std::vector<std::array<int, 3>> faces;
  auto near = [&](std::initializer_list<std::pair<int, int>> px) {
    float lo = 1e30f, hi = -1e30f;
    for (auto [x, y] : px) {
      const float z = depth.at<float>(y, x);
      lo = std::min(lo, z), hi = std::max(hi, z);
    }
    return hi - lo < max_jump_m;
  };
  for (int y = 0; y + 1 < H; ++y)
    for (int x = 0; x + 1 < W; ++x) {
      const int a = index[static_cast<std::size_t>(y) * W + x], b = index[static_cast<std::size_t>(y) * W + x + 1],
                c = index[static_cast<std::size_t>(y + 1) * W + x], d = index[static_cast<std::size_t>(y + 1) * W + x + 1];
      // Counter-clockwise seen from the camera (outward normals facing it).
      if (a >= 0 && b >= 0 && c >= 0 && near({{x, y}, {x + 1, y}, {x, y + 1}})) faces.push_back({a, c, b});
      if (b >= 0 && c >= 0 && d >= 0 && near({{x + 1, y}, {x, y + 1}, {x + 1, y + 1}})) faces.push_back({b, c, d});
    }
  st.faces = faces.size();
  char header[512];
  std::snprintf(header, sizeof header,
                "ply\nformat binary_little_endian 1.0\ncomment polarig geometry of camera %s: rig frame, metres\n"
                "element vertex %zu\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\n"
                "property float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
                "element face %zu\nproperty list uchar int vertex_indices\nend_header\n",
                cam.id.c_str(), st.vertices, st.faces);
  std::string buf(header);
  const std::size_t hlen = buf.size();
  buf.resize(hlen + st.vertices * 27 + st.faces * 13);
  char* p = buf.data() + hlen;
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      if (index[static_cast<std::size_t>(y) * W + x] < 0) continue;
      const cv::Vec3f q = pos.at<cv::Vec3f>(y, x), nn = normal.at<cv::Vec3f>(y, x);
      const float v[6] = {q[2], q[1], q[0], nn[2], nn[1], nn[0]};
      std::memcpy(p, v, sizeof v);
      p += sizeof v;
      const double a = albedo.empty() ? 0.8 : std::clamp(albedo.at<float>(y, x) / top, 0.0, 1.0);
      const auto g = static_cast<std::uint8_t>(std::lround(255 * (a <= 0.0031308 ? 12.92 * a : 1.055 * std::pow(a, 1 / 2.4) - 0.055)));
      p[0] = static_cast<char>(g), p[1] = static_cast<char>(g), p[2] = static_cast<char>(g);
      p += 3;
    }
  for (const auto& f : faces) {
    *p++ = 3;
    std::memcpy(p, f.data(), 12);
    p += 12;
  }
  if (Status s = writeFileAtomic(file, buf, true); !s) return std::move(s).error();
  return st;
}

}  // namespace polarig::geometry
