// Analytic test scenes for the reconstruction: a sphere seen by a pinhole
// camera, shaded with the sim's closed-form continuous-emitter model
// (sim/README.md), and scoring helpers shared by the tests.
// Thread-safety: reentrant.
#pragma once

#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <vector>

#include <Eigen/Dense>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "polarig/reconstruction/reconstruct.h"
#include "polarig/reconstruction/undistort.h"

namespace polarig::recontest {

namespace fs = std::filesystem;
using nlohmann::json;
using reconstruction::CameraInfo;
using reconstruction::ShotFrame;

struct ShotDef {
  std::string pattern;
  std::string polarization;
};

inline std::vector<ShotDef> protocol15() {
  std::vector<ShotDef> s{{"dark", "cross"}};
  for (const char* pol : {"cross", "parallel"})
    for (const char* p : {"full", "x+", "x-", "y+", "y-", "z+", "z-"}) s.push_back({p, pol});
  return s;
}
inline std::vector<ShotDef> protocol8() {
  std::vector<ShotDef> s;
  for (const char* pol : {"cross", "parallel"})
    for (const char* p : {"full", "x+", "y+", "z+"}) s.push_back({p, pol});
  return s;
}

// A camera on a circle around the origin at `yaw_deg` from +z (and a little
// elevation), looking at the origin: X_cam = R X_rig + t (OpenCV axes).
inline CameraInfo lookAtCamera(const std::string& id, int w, int h, double f, double yaw_deg, double pitch_deg,
                               double dist) {
  const double yaw = yaw_deg * M_PI / 180, pitch = pitch_deg * M_PI / 180;
  const Eigen::Vector3d c(dist * std::sin(yaw) * std::cos(pitch), dist * std::sin(pitch),
                          dist * std::cos(yaw) * std::cos(pitch));
  const Eigen::Vector3d zc = (-c).normalized();                 // optical axis
  const Eigen::Vector3d xc = Eigen::Vector3d(0, -1, 0).cross(zc).normalized();  // image right
  const Eigen::Vector3d yc = zc.cross(xc);                       // image down
  Eigen::Matrix3d R;
  R.row(0) = xc.transpose();
  R.row(1) = yc.transpose();
  R.row(2) = zc.transpose();
  const Eigen::Vector3d t = -R * c;
  CameraInfo cam;
  cam.id = id;
  cam.width = w;
  cam.height = h;
  cam.bit_depth = 12;
  cam.black_level = 64;
  cam.fx = cam.fy = f;
  cam.cx = (w - 1) / 2.0;
  cam.cy = (h - 1) / 2.0;
  for (int r = 0; r < 3; ++r)
    for (int k = 0; k < 3; ++k) cam.rotation[static_cast<std::size_t>(r * 3 + k)] = R(r, k);
  for (int k = 0; k < 3; ++k) cam.translation[static_cast<std::size_t>(k)] = t(k);
  return cam;
}

struct Scene {
  double radius = 0.1;
  double ambient = 0.01;   // unpolarised, every shot
  double gain = 3000;      // DN per unit radiance
  double exponent = 40;    // Phong m
  double noise_scale = 0;  // 1: the sim's noise (4 e-/DN, 2 DN read)
  unsigned seed = 7;
};

struct Truth {
  cv::Mat normal;  // CV_32FC3 (z, y, x), 0 off the sphere
  cv::Mat albedo;  // CV_32FC1
  cv::Mat mask;    // CV_8UC1
};

inline double albedoAt(const Eigen::Vector3d& p) { return 0.55 + 0.2 * std::sin(40 * p.x()) * std::cos(30 * p.y()); }

// Renders the shots; `leds` for point:N.
inline std::vector<ShotFrame> render(const CameraInfo& cam, const std::vector<ShotDef>& defs,
                                     const std::vector<Vec3>& leds, const Scene& sc, Truth* truth = nullptr) {
  Eigen::Matrix3d R;
  for (int r = 0; r < 3; ++r)
    for (int k = 0; k < 3; ++k) R(r, k) = cam.rotation[static_cast<std::size_t>(r * 3 + k)];
  const Eigen::Vector3d t(cam.translation[0], cam.translation[1], cam.translation[2]);
  const Eigen::Vector3d c = -R.transpose() * t;
  const double ks = 0.12, cm = (sc.exponent + 1) / (sc.exponent + 2);
  std::vector<ShotFrame> out;
  std::mt19937 rng(sc.seed);
  std::normal_distribution<float> gauss(0, 1);
  if (truth) {
    truth->normal = cv::Mat(cam.height, cam.width, CV_32FC3, cv::Scalar::all(0));
    truth->albedo = cv::Mat(cam.height, cam.width, CV_32FC1, cv::Scalar::all(0));
    truth->mask = cv::Mat(cam.height, cam.width, CV_8UC1, cv::Scalar::all(0));
  }
  // Pixel centres to rays through the lens (pinhole when there is no distortion).
  const cv::Mat grid = reconstruction::undistortedGrid(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy,
                                                       cam.distortion);
  for (std::size_t s = 0; s < defs.size(); ++s) {
    auto pat = parsePattern(defs[s].pattern, static_cast<int>(leds.size()));
    const bool parallel = defs[s].polarization == "parallel";
    cv::Mat img(cam.height, cam.width, CV_16UC1);
    for (int y = 0; y < cam.height; ++y)
      for (int x = 0; x < cam.width; ++x) {
        const cv::Vec2f g = grid.at<cv::Vec2f>(y, x);
        const Eigen::Vector3d d = (R.transpose() * Eigen::Vector3d(g[0], g[1], 1)).normalized();
        double radiance = sc.ambient;
        const double b = c.dot(d), disc = b * b - (c.squaredNorm() - sc.radius * sc.radius);
        if (disc > 0) {
          const Eigen::Vector3d p = c + (-b - std::sqrt(disc)) * d;
          const Eigen::Vector3d n = p.normalized(), v = -d;
          const Eigen::Vector3d r = 2 * n.dot(v) * n - v;
          const double rho = albedoAt(p);
          double D = 0, S = 0;
          const Pattern& P = pat.value();
          if (P.kind == Pattern::Kind::Point) {
            const Vec3& l = leds[static_cast<std::size_t>(P.led)];
            const Eigen::Vector3d w = Eigen::Vector3d(l[0], l[1], l[2]).normalized();
            D = rho * std::max(0.0, n.dot(w));
            S = ks * std::pow(std::max(0.0, r.dot(w)), sc.exponent);
          } else if (P.kind != Pattern::Kind::Dark) {
            double a = 1;
            Eigen::Vector3d bb = Eigen::Vector3d::Zero();
            if (P.kind == Pattern::Kind::Gradient) {
              a = 0.5;
              bb[P.axis] = 0.5 * P.sign;
            }
            D = rho * (a + 2.0 / 3.0 * bb.dot(n));
            S = ks * (a + cm * bb.dot(r));
          }
          radiance += D / 2 + (parallel ? S : 0);
          if (truth && s == 0) {
            truth->normal.at<cv::Vec3f>(y, x) = cv::Vec3f(static_cast<float>(n.z()), static_cast<float>(n.y()),
                                                          static_cast<float>(n.x()));
            truth->albedo.at<float>(y, x) = static_cast<float>(rho);
            truth->mask.at<std::uint8_t>(y, x) = 255;
          }
        }
        double v = sc.gain * radiance;
        if (sc.noise_scale > 0) v += sc.noise_scale * std::sqrt(v / 4 + 4) * gauss(rng);
        v = std::clamp(std::round(v + cam.black_level), 0.0, 4095.0);
        img.at<std::uint16_t>(y, x) = static_cast<std::uint16_t>(v);
      }
    ShotFrame f;
    f.index = static_cast<int>(s);
    f.pattern = pat.value();
    f.polarization = parallel ? Polarization::Parallel : Polarization::Cross;
    f.image = img;
    f.file = "frames/" + cam.id + "/" + ShotSpec{f.pattern, f.polarization}.fileStem(f.index) + ".pgm";
    out.push_back(std::move(f));
  }
  return out;
}

struct Score {
  double mean_deg = 0;
  double rms_deg = 0;
  double max_deg = 0;
  std::size_t pixels = 0;
};

// Mean angular error between two (z, y, x) normal maps where both masks hold
// (and `extra`, when given).
inline Score angularError(const cv::Mat& est, const cv::Mat& truth, const cv::Mat& mask_a, const cv::Mat& mask_b,
                          const cv::Mat& extra = cv::Mat()) {
  Score s;
  double sum = 0, sum2 = 0;
  for (int y = 0; y < est.rows; ++y)
    for (int x = 0; x < est.cols; ++x) {
      if (!mask_a.at<std::uint8_t>(y, x) || !mask_b.at<std::uint8_t>(y, x)) continue;
      if (!extra.empty() && !extra.at<std::uint8_t>(y, x)) continue;
      const cv::Vec3f a = est.at<cv::Vec3f>(y, x), b = truth.at<cv::Vec3f>(y, x);
      const double na = cv::norm(a), nb = cv::norm(b);
      if (na <= 0 || nb <= 0) continue;
      const double c = std::clamp(static_cast<double>(a.dot(b)) / (na * nb), -1.0, 1.0);
      const double deg = std::acos(c) * 180 / M_PI;
      sum += deg;
      sum2 += deg * deg;
      s.max_deg = std::max(s.max_deg, deg);
      ++s.pixels;
    }
  s.mean_deg = s.pixels ? sum / static_cast<double>(s.pixels) : 180;
  s.rms_deg = s.pixels ? std::sqrt(sum2 / static_cast<double>(s.pixels)) : 180;
  return s;
}

// Coefficient of variation of est / truth over both masks.
inline double ratioCv(const cv::Mat& est, const cv::Mat& truth, const cv::Mat& mask_a, const cv::Mat& mask_b,
                      const cv::Mat& extra = cv::Mat()) {
  double s = 0, s2 = 0;
  std::size_t n = 0;
  for (int y = 0; y < est.rows; ++y)
    for (int x = 0; x < est.cols; ++x) {
      if (!mask_a.at<std::uint8_t>(y, x) || !mask_b.at<std::uint8_t>(y, x)) continue;
      if (!extra.empty() && !extra.at<std::uint8_t>(y, x)) continue;
      const double t = truth.at<float>(y, x);
      if (t <= 0) continue;
      const double r = est.at<float>(y, x) / t;
      s += r;
      s2 += r * r;
      ++n;
    }
  if (n < 2) return 1e9;
  const double mean = s / static_cast<double>(n);
  return std::sqrt(std::max(0.0, s2 / static_cast<double>(n) - mean * mean)) / mean;
}

// Writes a take directory (take.json + PGM frames) of one or more cameras.
inline void writeTake(const fs::path& dir, const std::vector<CameraInfo>& cams,
                      const std::vector<std::vector<ShotFrame>>& frames, const std::vector<Vec3>& leds,
                      const std::vector<ShotDef>& defs) {
  fs::create_directories(dir);
  json m = {{"format", "polarig.take/1"}, {"take_id", "001-test"}, {"status", "complete"}};
  json proto = json::array();
  for (const auto& d : defs) proto.push_back({{"pattern", d.pattern}, {"polarization", d.polarization}});
  m["protocol"] = {{"name", "test"}, {"shots", proto}};
  m["leds"] = json::array();
  for (const auto& l : leds) m["leds"].push_back({l[0], l[1], l[2]});
  m["cameras"] = json::array();
  for (const auto& c : cams)
    m["cameras"].push_back({{"id", c.id}, {"width", c.width}, {"height", c.height}, {"pixel_format", "Mono16"},
                            {"bit_depth", c.bit_depth}, {"black_level", c.black_level},
                            {"intrinsics", {{"fx", c.fx}, {"fy", c.fy}, {"cx", c.cx}, {"cy", c.cy}}},
                            {"rotation", c.rotation}, {"translation", c.translation}});
  m["shots"] = json::array();
  for (std::size_t s = 0; s < defs.size(); ++s) {
    json shot = {{"index", s}, {"pattern", defs[s].pattern}, {"polarization", defs[s].polarization},
                 {"frames", json::array()}};
    for (std::size_t c = 0; c < cams.size(); ++c) {
      const ShotFrame& f = frames[c][s];
      fs::create_directories((dir / f.file).parent_path());
      cv::imwrite((dir / f.file).string(), f.image);
      shot["frames"].push_back({{"camera", cams[c].id}, {"file", f.file}});
    }
    m["shots"].push_back(shot);
  }
  std::ofstream(dir / "take.json") << m.dump(2);
}

inline cv::Mat readExr(const fs::path& p) {
  setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0);
  return cv::imread(p.string(), cv::IMREAD_UNCHANGED);
}

}  // namespace polarig::recontest
