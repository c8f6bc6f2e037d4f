// Synthetic cameras, board poses and rendered ChArUco images for the geometry
// tests: known truth, made here (no simulator), so the solvers are checked on
// their own.
#pragma once

#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/aruco/charuco.hpp>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "polarig/geometry/calibration.h"
#include "polarig/geometry/camera_model.h"

namespace polarig::geotest {

namespace fs = std::filesystem;
using geometry::BoardSpec;
using geometry::CameraModel;
using nlohmann::json;

inline cv::Matx33d rotationXYZ(double ax_deg, double ay_deg, double az_deg) {
  cv::Matx33d R;
  cv::Rodrigues(cv::Vec3d(ax_deg, 0, 0) * (CV_PI / 180), R);
  cv::Matx33d Ry, Rz;
  cv::Rodrigues(cv::Vec3d(0, ay_deg, 0) * (CV_PI / 180), Ry);
  cv::Rodrigues(cv::Vec3d(0, 0, az_deg) * (CV_PI / 180), Rz);
  return Rz * Ry * R;
}

// A camera at `centre` (rig frame) looking at `target`, rig +y up.
inline CameraModel lookAt(const std::string& id, int w, int h, double f, cv::Vec3d centre, cv::Vec3d target,
                          std::array<double, 5> dist = {0, 0, 0, 0, 0}) {
  CameraModel c;
  c.id = id;
  c.width = w, c.height = h;
  c.fx = f, c.fy = f * 1.0007, c.cx = w / 2.0 + 3.3, c.cy = h / 2.0 - 2.1;
  c.distortion = dist;
  c.has_distortion = true;
  const cv::Vec3d z = cv::normalize(target - centre);
  const cv::Vec3d x = cv::normalize(z.cross(cv::Vec3d(0, 1, 0)));  // camera x right
  const cv::Vec3d y = z.cross(x);                                  // camera y down
  for (int j = 0; j < 3; ++j) c.R(0, j) = x[j], c.R(1, j) = y[j], c.R(2, j) = z[j];
  c.t = -(c.R * centre);
  return c;
}

inline BoardSpec testBoard() { return {9, 7, 0.03, 0.022, "DICT_5X5_100"}; }

// Board-to-rig of the reference pose (board centre at the origin, face to +z).
inline cv::Matx44d referenceBoard(const BoardSpec& b) {
  return cv::Matx44d(1, 0, 0, -b.squares_x * b.square_m / 2, 0, -1, 0, b.squares_y * b.square_m / 2, 0, 0, -1, 0,
                     0, 0, 0, 1);
}

// Board poses: the reference first, then tilted and shifted copies.
// Tilts up to `tilt_deg` about x and y (what constrains focal length and
// principal point), shifts up to `shift_m` across the view.
inline std::vector<cv::Matx44d> boardPoses(const BoardSpec& b, int n, unsigned seed = 7, double tilt_deg = 45,
                                           double shift_m = 0.07) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> ang(-tilt_deg, tilt_deg), off(-shift_m, shift_m);
  std::vector<cv::Matx44d> out{referenceBoard(b)};
  for (int i = 1; i < n; ++i) {
    const cv::Matx33d R = rotationXYZ(ang(rng), ang(rng), ang(rng) * 0.5);
    cv::Matx44d M = cv::Matx44d::eye();
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) M(r, c) = R(r, c);
    M(0, 3) = off(rng), M(1, 3) = off(rng), M(2, 3) = off(rng) * 3;  // nearer and farther too
    out.push_back(M * referenceBoard(b));
  }
  return out;
}

inline cv::Matx44d rigToCam(const CameraModel& c) {
  cv::Matx44d m = cv::Matx44d::eye();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) m(i, j) = c.R(i, j);
    m(i, 3) = c.t[i];
  }
  return m;
}

// The board's chessboard corners projected into a camera (with its
// distortion), kept where inside the image, plus Gaussian noise.
inline geometry::BoardView projectBoard(const BoardSpec& b, const CameraModel& c, const cv::Matx44d& board_to_rig,
                                        int shot, double noise_px, std::mt19937& rng) {
  const cv::Matx44d b2c = rigToCam(c) * board_to_rig;
  cv::Matx33d R;
  cv::Vec3d t;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) R(i, j) = b2c(i, j);
    t[i] = b2c(i, 3);
  }
  cv::Vec3d r;
  cv::Rodrigues(R, r);
  const auto X = geometry::boardCorners(b);
  std::vector<cv::Point2d> uv;
  cv::projectPoints(X, r, t, cv::Mat(c.K()), c.distCoeffs(), uv);
  std::normal_distribution<double> n(0, noise_px);
  geometry::BoardView v;
  v.shot = shot;
  for (std::size_t k = 0; k < uv.size(); ++k) {
    if (uv[k].x < 2 || uv[k].y < 2 || uv[k].x > c.width - 3 || uv[k].y > c.height - 3) continue;
    v.corners.emplace_back(static_cast<float>(uv[k].x + n(rng)), static_cast<float>(uv[k].y + n(rng)));
    v.ids.push_back(static_cast<int>(k));
  }
  return v;
}

// A 16-bit image of the board through camera c (lens distortion included),
// rendered at 2x2 samples per pixel; background `bg`, white squares `white`.
inline cv::Mat renderBoard(const BoardSpec& b, const CameraModel& c, const cv::Matx44d& board_to_rig, double white,
                           double bg, double noise_dn, std::mt19937& rng) {
  const int pps = 200;  // board image pixels per square
  auto dict = cv::aruco::getPredefinedDictionary(cv::aruco::DICT_5X5_100);
  auto board = cv::aruco::CharucoBoard::create(b.squares_x, b.squares_y, static_cast<float>(b.square_m),
                                               static_cast<float>(b.marker_m), dict);
  cv::Mat tex;
  board->draw(cv::Size(b.squares_x * pps, b.squares_y * pps), tex, 0, 1);
  tex.convertTo(tex, CV_32F, 1.0 / 255);
  CameraModel hi = c;
  hi.width *= 2, hi.height *= 2;
  hi.fx *= 2, hi.fy *= 2, hi.cx = 2 * c.cx + 0.5, hi.cy = 2 * c.cy + 0.5;
  const cv::Mat grid = geometry::undistortedGrid(hi);
  const cv::Matx44d b2c = rigToCam(c) * board_to_rig;
  const cv::Vec3d n(b2c(0, 2), b2c(1, 2), b2c(2, 2)), t0(b2c(0, 3), b2c(1, 3), b2c(2, 3));
  cv::Mat mapx(hi.height, hi.width, CV_32F), mapy(hi.height, hi.width, CV_32F);
  for (int y = 0; y < hi.height; ++y)
    for (int x = 0; x < hi.width; ++x) {
      const cv::Vec2f g = grid.at<cv::Vec2f>(y, x);
      const cv::Vec3d d(g[0], g[1], 1);
      const double s = n.dot(t0) / n.dot(d);
      const cv::Vec3d p = s * d - t0;
      // Board coordinates: the transpose of the board's rotation.
      const double X = b2c(0, 0) * p[0] + b2c(1, 0) * p[1] + b2c(2, 0) * p[2];
      const double Y = b2c(0, 1) * p[0] + b2c(1, 1) * p[1] + b2c(2, 1) * p[2];
      mapx.at<float>(y, x) = static_cast<float>(s > 0 ? X / b.square_m * pps - 0.5 : -1e6);
      mapy.at<float>(y, x) = static_cast<float>(s > 0 ? Y / b.square_m * pps - 0.5 : -1e6);
    }
  cv::Mat hiimg;
  cv::remap(tex, hiimg, mapx, mapy, cv::INTER_LINEAR, cv::BORDER_CONSTANT, cv::Scalar(-1));
  cv::Mat lo;
  hiimg.setTo(-1, hiimg < -0.5);
  cv::Mat bgmask = hiimg < -0.5;
  hiimg.setTo(0, bgmask);
  cv::Mat lit = hiimg * (white - 0.05 * white) + 0.05 * white;
  lit.setTo(bg, bgmask);
  cv::resize(lit, lo, cv::Size(c.width, c.height), 0, 0, cv::INTER_AREA);
  cv::Mat noise(lo.size(), CV_32F);
  cv::randn(noise, 0, noise_dn);
  (void)rng;
  lo += noise;
  cv::Mat out;
  lo.convertTo(out, CV_16U);
  return out;
}

}  // namespace polarig::geotest
