// A textured height-field surface facing +z (rig frame) rendered through
// calibrated cameras: truth depth, normals and the diffuse image each camera
// sees, for the stereo and refinement tests.
#pragma once

#include <cmath>
#include <random>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/core/utility.hpp>

#include "polarig/geometry/camera_model.h"
#include "polarig/reconstruction/undistort.h"

namespace polarig::geotest {

// z = h(x, y): a nose-like bump, a brow-like ridge and mm-scale relief.
struct Surface {
  double bump = 0.04, bump_sigma = 0.035, ridge = 0.01, relief = 0.0004;
  double height(double x, double y) const {
    return bump * std::exp(-(x * x + y * y) / (2 * bump_sigma * bump_sigma)) +
           ridge * std::exp(-std::pow((y - 0.04) / 0.012, 2)) +
           relief * std::sin(2 * M_PI * x / 0.006) * std::sin(2 * M_PI * y / 0.008);
  }
  cv::Vec3d normal(double x, double y) const {  // rig frame, +z side
    const double e = 1e-6;
    const double hx = (height(x + e, y) - height(x - e, y)) / (2 * e);
    const double hy = (height(x, y + e) - height(x, y - e)) / (2 * e);
    return cv::normalize(cv::Vec3d(-hx, -hy, 1));
  }
};

// Value noise: pore- and freckle-scale albedo the matcher can lock onto.
class Texture {
 public:
  explicit Texture(unsigned seed = 4) {
    std::mt19937 rng(seed);
    std::uniform_real_distribution<float> u(0, 1);
    for (auto& v : fine_) v = u(rng);
    for (auto& v : coarse_) v = u(rng);
  }
  double albedo(double x, double y) const {
    return 0.35 + 0.25 * sample(fine_, x / 0.0009, y / 0.0009) + 0.25 * sample(coarse_, x / 0.004, y / 0.004);
  }

 private:
  static constexpr int kN = 512;
  static double sample(const std::vector<float>& g, double u, double v) {
    const double fu = u - std::floor(u), fv = v - std::floor(v);
    const int iu = static_cast<int>(std::floor(u)) & (kN - 1), iv = static_cast<int>(std::floor(v)) & (kN - 1);
    auto at = [&](int a, int b) { return g[static_cast<std::size_t>((b & (kN - 1)) * kN + (a & (kN - 1)))]; };
    const double su = fu * fu * (3 - 2 * fu), sv = fv * fv * (3 - 2 * fv);
    return (at(iu, iv) * (1 - su) + at(iu + 1, iv) * su) * (1 - sv) + (at(iu, iv + 1) * (1 - su) + at(iu + 1, iv + 1) * su) * sv;
  }
  std::vector<float> fine_ = std::vector<float>(kN * kN), coarse_ = std::vector<float>(kN * kN);
};

struct SurfaceView {
  cv::Mat image;   // CV_32FC1 albedo seen (diffuse under uniform light)
  cv::Mat depth;   // CV_32FC1 camera z, 0 off the patch
  cv::Mat normal;  // CV_32FC3 (z, y, x) rig frame
  cv::Mat mask;    // CV_8UC1
};

// Ray casting onto the height field (secant iterations from the z = 0
// plane), the patch |x|, |y| < half_m. `supersample` x supersample rays per pixel for the image.
inline SurfaceView renderSurface(const geometry::CameraModel& c, const Surface& s, const Texture& tex,
                                 double half_m = 0.1, int supersample = 2) {
  SurfaceView v;
  v.image = cv::Mat(c.height, c.width, CV_32FC1, cv::Scalar(0));
  v.depth = cv::Mat(c.height, c.width, CV_32FC1, cv::Scalar(0));
  v.normal = cv::Mat(c.height, c.width, CV_32FC3, cv::Scalar::all(0));
  v.mask = cv::Mat(c.height, c.width, CV_8UC1, cv::Scalar(0));
  const int ss = supersample;
  const cv::Mat grid = reconstruction::undistortedGrid(c.width * ss, c.height * ss, c.fx * ss, c.fy * ss,
                                                       c.cx * ss + (ss - 1) / 2.0, c.cy * ss + (ss - 1) / 2.0,
                                                       c.distortion);
  const cv::Mat grid1 = reconstruction::undistortedGrid(c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.distortion);
  const cv::Vec3d o = c.centre();
  const cv::Matx33d Rt = c.R.t();
  auto cast = [&](const cv::Vec2f& g, cv::Vec3d& p, double& t) {
    const cv::Vec3d d = Rt * cv::Vec3d(g[0], g[1], 1);  // camera z = 1 per unit t
    auto f = [&](double tt) {
      const cv::Vec3d q = o + tt * d;
      return q[2] - s.height(q[0], q[1]);
    };
    double t0 = -o[2] / d[2], t1 = t0 * 0.97;
    double f0 = f(t0), f1 = f(t1);
    for (int i = 0; i < 30 && std::abs(f1) > 1e-10; ++i) {
      const double t2 = t1 - f1 * (t1 - t0) / (f1 - f0);
      t0 = t1, f0 = f1, t1 = t2, f1 = f(t1);
    }
    t = t1;
    p = o + t * d;
    return std::abs(p[0]) < half_m && std::abs(p[1]) < half_m && std::abs(f1) < 1e-8;
  };
  cv::parallel_for_(cv::Range(0, c.height), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y)
      for (int x = 0; x < c.width; ++x) {
        cv::Vec3d p;
        double t;
        const bool hit = cast(grid1.at<cv::Vec2f>(y, x), p, t);
        if (hit) {
          v.depth.at<float>(y, x) = static_cast<float>(t);  // camera z: d has unit z
          const cv::Vec3d n = s.normal(p[0], p[1]);
          v.normal.at<cv::Vec3f>(y, x) =
              cv::Vec3f(static_cast<float>(n[2]), static_cast<float>(n[1]), static_cast<float>(n[0]));
          v.mask.at<std::uint8_t>(y, x) = 255;
        }
        if (ss == 1) {
          v.image.at<float>(y, x) = hit ? static_cast<float>(tex.albedo(p[0], p[1])) : 0.f;
          continue;
        }
        double sum = 0;
        for (int j = 0; j < ss; ++j)
          for (int i = 0; i < ss; ++i)
            if (cast(grid.at<cv::Vec2f>(y * ss + j, x * ss + i), p, t)) sum += tex.albedo(p[0], p[1]);
        v.image.at<float>(y, x) = static_cast<float>(sum / (ss * ss));
      }
  });
  return v;
}

}  // namespace polarig::geotest
