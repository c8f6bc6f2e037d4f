// The rendering model, noiseless and unquantised: TECHNIQUE.md's gradient
// ratios must give back the true normal for both diffuse and specular.
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cstdio>

#include "polarig/sim/scene.h"
#include "sim_rig.h"

namespace polarig::sim {
namespace {

double angleDeg(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  return std::acos(std::clamp(a.normalized().dot(b.normalized()), -1.0, 1.0)) * 180.0 / M_PI;
}

struct Views {
  HeadParams head;
  HeadModel model{head};
  CameraView view = CameraView::build(model, test::frontalCalibration(160, 120));
};

TEST(Scene, RayCastSeesTheHeadWithVaryingMaterial) {
  Views v;
  ASSERT_GT(v.view.size(), 160u * 120u / 5);
  ASSERT_LT(v.view.size(), 160u * 120u / 2);
  const auto [amin, amax] = std::minmax_element(v.view.albedo.begin(), v.view.albedo.end());
  EXPECT_GE(*amin, 0.3f);
  EXPECT_LE(*amax, 0.8f);
  EXPECT_GT(*amax - *amin, 0.2f);
  const auto [smin, smax] = std::minmax_element(v.view.specular.begin(), v.view.specular.end());
  EXPECT_GE(*smin, 0.05f);
  EXPECT_LE(*smax, 0.2f);
  EXPECT_GT(*smax - *smin, 0.05f);
  // The centre pixel looks straight at the front of the head: normal near +z.
  const std::uint32_t centre = 60 * 160 + 80;
  auto it = std::find(v.view.pixel.begin(), v.view.pixel.end(), centre);
  ASSERT_NE(it, v.view.pixel.end());
  const std::size_t i = static_cast<std::size_t>(it - v.view.pixel.begin());
  EXPECT_LT(angleDeg({v.view.nx[i], v.view.ny[i], v.view.nz[i]}, {0, 0, 1}), 15.0);
  EXPECT_GT(v.view.vz[i], 0.99f);
}

TEST(Scene, BumpsTiltNormalsByAFewDegrees) {
  HeadParams flat_params;
  flat_params.bump_deg = 0;
  HeadModel bumpy{HeadParams{}}, flat{flat_params};
  double sum = 0;
  int n = 0;
  for (double x = -0.04; x <= 0.04; x += 0.002)
    for (double y = -0.05; y <= 0.05; y += 0.005) {
      Vec3 hit;
      ASSERT_TRUE(bumpy.intersect({x, y, 1.0}, {0, 0, -1}, hit));
      const auto a = bumpy.sample(hit).normal, b = flat.sample(hit).normal;
      sum += angleDeg({a[0], a[1], a[2]}, {b[0], b[1], b[2]});
      ++n;
    }
  EXPECT_GT(sum / n, 0.5);
  EXPECT_LT(sum / n, 8.0);
}

TEST(Scene, LambertianRatioMatchesTechnique) {
  Views v;
  const auto leds = test::fibonacciLeds(150);
  const Shading full = shade(v.view, Pattern::full(), leds, v.head);
  const Shading xp = shade(v.view, Pattern::gradient(0, 1), leds, v.head);
  for (std::size_t i = 0; i < v.view.size(); i += 97) {
    EXPECT_NEAR(full.diffuse[i], v.view.albedo[i], 1e-6);
    EXPECT_NEAR(xp.diffuse[i] / full.diffuse[i], 0.5 + v.view.nx[i] / 3.0, 1e-5);
  }
}

TEST(Scene, GradientsGiveBackTheTrueNormalDiffuseAndSpecular) {
  Views v;
  const auto leds = test::fibonacciLeds(150);
  Shading plus[3], minus[3];
  for (int a = 0; a < 3; ++a) {
    plus[a] = shade(v.view, Pattern::gradient(a, 1), leds, v.head);
    minus[a] = shade(v.view, Pattern::gradient(a, -1), leds, v.head);
  }
  const Shading full = shade(v.view, Pattern::full(), leds, v.head);
  double worst_d = 0, worst_s = 0, worst_s_ratio = 0;
  for (std::size_t i = 0; i < v.view.size(); ++i) {
    const Eigen::Vector3d n(v.view.nx[i], v.view.ny[i], v.view.nz[i]);
    const Eigen::Vector3d view_dir(v.view.vx[i], v.view.vy[i], v.view.vz[i]);
    if (n.dot(view_dir) < 0.1) continue;  // grazing silhouette
    Eigen::Vector3d d, s, s_ratio;
    for (int a = 0; a < 3; ++a) {
      d[a] = plus[a].diffuse[i] - minus[a].diffuse[i];
      s[a] = plus[a].specular[i] - minus[a].specular[i];
      s_ratio[a] = 2 * plus[a].specular[i] / full.specular[i] - 1;  // Ma 2007 form
    }
    worst_d = std::max(worst_d, angleDeg(d, n));
    // Specular: the ratios give the reflection vector r; n = normalize(r + v).
    worst_s = std::max(worst_s, angleDeg(s.normalized() + view_dir, n));
    worst_s_ratio = std::max(worst_s_ratio, angleDeg(s_ratio.normalized() + view_dir, n));
  }
  EXPECT_LT(worst_d, 0.01);
  EXPECT_LT(worst_s, 0.01);
  EXPECT_LT(worst_s_ratio, 0.01);
}

TEST(Scene, PointLightIsLambertPlusPhong) {
  Views v;
  const auto leds = test::fibonacciLeds(150);
  const Shading p = shade(v.view, Pattern::point(3), leds, v.head);
  const Eigen::Vector3d w(leds[3][0], leds[3][1], leds[3][2]);
  for (std::size_t i = 0; i < v.view.size(); i += 53) {
    const Eigen::Vector3d n(v.view.nx[i], v.view.ny[i], v.view.nz[i]);
    EXPECT_NEAR(p.diffuse[i], v.view.albedo[i] * std::max(0.0, n.dot(w)), 1e-5);
  }
  const Shading dark = shade(v.view, Pattern::dark(), leds, v.head);
  EXPECT_EQ(*std::max_element(dark.diffuse.begin(), dark.diffuse.end()), 0.0f);
}

}  // namespace
}  // namespace polarig::sim

namespace polarig::sim {
namespace {

// The embedded sim rig's cam0 (config/rig.sim.json): 10 degrees off axis, 1 m.
TEST(Scene, EmbeddedRigCameraFramesTheHead) {
  drivers::CameraCalibration c;
  c.width = 1024;
  c.height = 768;
  c.fx = c.fy = 2900;
  c.cx = 511.5;
  c.cy = 383.5;
  c.rotation = {0.984807753012, 0, 0.173648177667, 0, -1, 0, 0.173648177667, 0, -0.984807753012};
  c.translation = {0, 0, 1};
  const CameraView v = CameraView::build(HeadModel(HeadParams{}), c);
  const double cover = static_cast<double>(v.size()) / (1024.0 * 768.0);
  EXPECT_GT(cover, 0.25);
  EXPECT_LT(cover, 0.75);
}

}  // namespace
}  // namespace polarig::sim

#include <opencv2/calib3d.hpp>

#include "polarig/sim/lens.h"
#include "truth.h"

namespace polarig::sim {
namespace {

TEST(Lens, UndistortInvertsOpenCvsModel) {
  const LensModel lens{{-0.21, 0.15, 0.0012, -0.0008, -0.03}};
  std::vector<cv::Point3d> pts;
  for (double x = -0.3; x <= 0.3; x += 0.05)
    for (double y = -0.22; y <= 0.22; y += 0.05) pts.push_back({x, y, 1.0});
  // OpenCV's projection with an identity camera gives the distorted points.
  std::vector<cv::Point2d> proj;
  const cv::Mat K = cv::Mat::eye(3, 3, CV_64F), zero = cv::Mat::zeros(3, 1, CV_64F);
  cv::projectPoints(pts, zero, zero, K, std::vector<double>(lens.k.begin(), lens.k.end()), proj);
  for (std::size_t i = 0; i < pts.size(); ++i) {
    const auto d = lens.distort(pts[i].x, pts[i].y);
    EXPECT_NEAR(d[0], proj[i].x, 1e-12);
    EXPECT_NEAR(d[1], proj[i].y, 1e-12);
    double x = 0, y = 0;
    ASSERT_TRUE(lens.undistort(d[0], d[1], x, y));
    EXPECT_NEAR(x, pts[i].x, 1e-12);
    EXPECT_NEAR(y, pts[i].y, 1e-12);
  }
  double x = 0, y = 0;
  // A model that folds over: no inverse far out.
  EXPECT_FALSE(LensModel({-2.0, 0, 0, 0, 0}).undistort(0.5, 0.5, x, y));
}

// Every pixel's truth position, projected by OpenCV with the camera's
// calibration and distortion, lands on that pixel's centre; its depth is the
// point's camera z.
TEST(Scene, DistortedCameraTruthProjectsOntoItsPixels) {
  drivers::CameraCalibration c = test::frontalCalibration(200, 150);
  c.distortion = {-0.12, 0.2, 0.0005, -0.0004, 0};
  const CameraView v = CameraView::build(HeadModel(HeadParams{}), c);
  ASSERT_GT(v.size(), 5000u);
  std::vector<cv::Point3d> pts;
  std::vector<std::size_t> which;
  for (std::size_t i = 0; i < v.size(); i += 7) {
    pts.push_back({v.px[i], v.py[i], v.pz[i]});
    which.push_back(i);
  }
  const cv::Matx33d R(c.rotation.data());
  cv::Mat rvec;
  cv::Rodrigues(R, rvec);
  const cv::Mat tvec = (cv::Mat_<double>(3, 1) << c.translation[0], c.translation[1], c.translation[2]);
  const cv::Matx33d K(c.fx, 0, c.cx, 0, c.fy, c.cy, 0, 0, 1);
  std::vector<cv::Point2d> proj;
  cv::projectPoints(pts, rvec, tvec, K, std::vector<double>(c.distortion.begin(), c.distortion.end()), proj);
  double worst = 0, shift = 0;
  for (std::size_t j = 0; j < pts.size(); ++j) {
    const double px = v.pixel[which[j]] % 200, py = v.pixel[which[j]] / 200;
    worst = std::max(worst, std::hypot(proj[j].x - px, proj[j].y - py));
  }
  // float positions at 0.6 m: ~1e-7 m, i.e. ~5e-5 px.
  EXPECT_LT(worst, 2e-3);
  // And the distortion really moves rays: without it the same points miss by pixels.
  std::vector<cv::Point2d> ideal;
  cv::projectPoints(pts, rvec, tvec, K, cv::noArray(), ideal);
  for (std::size_t j = 0; j < pts.size(); ++j) shift = std::max(shift, cv::norm(ideal[j] - proj[j]));
  EXPECT_GT(shift, 0.1);  // and 100 times the error above
}

TEST(Scene, TruthDepthIsCameraZOfThePosition) {
  test::SimRig r({}, 1, 8, {}, {}, {}, [] {
    drivers::CameraCalibration c = test::frontalCalibration(120, 90);
    c.distortion = {-0.1, 0.05, 0, 0, 0};
    return c;
  }());
  ASSERT_TRUE(r.ok()) << r.build_error;
  const auto files = r.cam().takeAttachments();
  const auto t = test::loadTruth(files, "cam0");
  const cv::Mat pos = test::decode(t.files.at("truth/cam0/position.exr"));
  const cv::Mat depth = test::decode(t.files.at("truth/cam0/depth.exr"));
  ASSERT_EQ(pos.type(), CV_32FC3);
  ASSERT_EQ(depth.type(), CV_32FC1);
  const auto cal = r.model().calibration;
  int on = 0;
  for (int y = 0; y < 90; ++y)
    for (int x = 0; x < 120; ++x) {
      const cv::Vec3f p = pos.at<cv::Vec3f>(y, x);  // B, G, R = z, y, x
      const float d = depth.at<float>(y, x);
      if (!t.mask.at<uchar>(y, x)) {
        EXPECT_EQ(d, 0.0f);
        EXPECT_EQ(p, cv::Vec3f(0, 0, 0));
        continue;
      }
      ++on;
      // Frontal camera at z = 0.6 looking down -z: depth = 0.6 - z.
      EXPECT_NEAR(d, cal.translation[2] - p[0], 1e-6);
      EXPECT_GT(d, 0.4f);
    }
  EXPECT_GT(on, 1000);
  const auto cam = nlohmann::json::parse(t.files.at("truth/cam0/camera.json"));
  EXPECT_EQ(cam.at("distortion").get<std::vector<double>>(), (std::vector<double>{-0.1, 0.05, 0, 0, 0}));
  EXPECT_EQ(cam.at("intrinsics").at("fx").get<double>(), cal.fx);
}

}  // namespace
}  // namespace polarig::sim

namespace polarig::sim {
namespace {

HeadParams faceParams(double bump_deg = 0) {
  HeadParams h;
  h.shape = HeadShape::Face;
  h.bump_deg = bump_deg;
  return h;
}

// Depth along a ray straight down -z at (x, y): the face's z there.
double faceZ(const HeadModel& head, double x, double y) {
  Vec3 hit;
  EXPECT_TRUE(head.intersect({x, y, 1.0}, {0, 0, -1}, hit)) << x << ", " << y;
  return hit[2];
}

TEST(Face, HasANoseEyeSocketsLipsAndChin) {
  const HeadModel face(faceParams()), ellipsoid(HeadParams{});
  // What the face adds to the ellipsoid along the radius through the front
  // ellipsoid point at (x, y) (the face's own parametrisation, scene.cpp).
  auto relief = [&](double x, double y) {
    const Eigen::Vector3d w = Eigen::Vector3d(x, y, faceZ(ellipsoid, x, y)).normalized();
    const Vec3 from{w.x(), w.y(), w.z()}, dir{-w.x(), -w.y(), -w.z()};
    Vec3 a, b;
    EXPECT_TRUE(face.intersect(from, dir, a));
    EXPECT_TRUE(ellipsoid.intersect(from, dir, b));
    return Eigen::Vector3d(a[0], a[1], a[2]).norm() - Eigen::Vector3d(b[0], b[1], b[2]).norm();
  };
  const double tip = faceZ(face, 0, -0.022), cheek = faceZ(face, 0.045, -0.022);
  EXPECT_GT(tip - cheek, 0.02);  // the nose stands out
  EXPECT_GT(relief(0, -0.022), 0.013);
  EXPECT_LT(faceZ(face, 0.032, 0.028), faceZ(face, 0.032, 0.043) - 0.004);  // socket under the brow
  EXPECT_LT(relief(0.032, 0.030), -0.003);
  EXPECT_GT(relief(0.046, -0.008), 0.004);                // cheekbones
  EXPECT_GT(relief(0, -0.059), relief(0, -0.052) + 0.002);  // lower lip before the lip line
  EXPECT_GT(relief(0, -0.046), relief(0, -0.052) + 0.002);  // and the upper lip
  EXPECT_GT(relief(0, -0.084), relief(0, -0.068) + 0.004);  // chin before the fold
  // The back of the head is the plain ellipsoid.
  Vec3 hit, plain;
  ASSERT_TRUE(face.intersect({0.0, -0.022, -1.0}, {0, 0, 1}, hit));
  ASSERT_TRUE(ellipsoid.intersect({0.0, -0.022, -1.0}, {0, 0, 1}, plain));
  EXPECT_NEAR(hit[2], plain[2], 1e-8);
}

// The truth is one surface: position differences between neighbouring pixels
// are tangent to the true normal (bumps off, so the normal is the shape's),
// and each position lies on the camera ray of its pixel.
TEST(Face, TruthNormalsAreTheSurfaceOfTheTruthPositions) {
  HeadParams h = faceParams();
  h.supersample = 1;
  const HeadModel face(h);
  const auto cal = test::frontalCalibration(640, 480, 0.7);  // 0.7 mm per pixel
  const CameraView v = CameraView::build(face, cal);
  std::map<std::uint32_t, std::size_t> at;
  for (std::size_t i = 0; i < v.size(); ++i) at[v.pixel[i]] = i;
  int checked = 0, bad = 0;
  for (std::size_t i = 0; i < v.size(); ++i) {
    const auto right = at.find(v.pixel[i] + 1), left = at.find(v.pixel[i] - 1);
    if (right == at.end() || left == at.end()) continue;
    const Eigen::Vector3d a(v.px[left->second], v.py[left->second], v.pz[left->second]);
    const Eigen::Vector3d b(v.px[right->second], v.py[right->second], v.pz[right->second]);
    const Eigen::Vector3d n(v.nx[i], v.ny[i], v.nz[i]);
    if ((b - a).norm() > 0.004) continue;  // a depth jump at an occluding edge
    ++checked;
    // The chord over two pixels against the tangent at the middle: about 1
    // degree where the nose curves most.
    if (std::abs(n.dot((b - a).normalized())) > 0.035) ++bad;
  }
  std::printf("tangent check: %d of %d pixels over 2 degrees\n", bad, checked);
  EXPECT_GT(checked, 30000);
  EXPECT_LT(bad, checked / 200);
}

TEST(Face, PointLightCastsTheNoseShadowAndSpheresDoNot) {
  HeadParams h = faceParams();
  h.supersample = 1;
  const HeadModel face(h);
  const CameraView v = CameraView::build(face, test::frontalCalibration(200, 150, 0.7));
  // A light low on the right: the nose shadows the cheek on its left.
  const Eigen::Vector3d w = Eigen::Vector3d(1.0, 0.0, 0.45).normalized();
  const std::vector<Vec3> leds{{w.x(), w.y(), w.z()}};
  const Shading lit = shade(v, Pattern::point(0), leds, face);
  int beside_nose = 0;
  for (std::size_t i = 0; i < v.size(); ++i) {
    const Eigen::Vector3d n(v.nx[i], v.ny[i], v.nz[i]);
    if (n.dot(w) <= 0.2 || lit.diffuse[i] != 0.0f) continue;
    const bool left_of_nose = v.px[i] < 0 && v.px[i] > -0.03 && v.py[i] > -0.04 && v.py[i] < 0.015;
    if (left_of_nose) ++beside_nose;
    EXPECT_LT(v.px[i], 0.04f) << v.py[i];  // the right cheek faces the light, unshadowed
  }
  EXPECT_GT(beside_nose, 20);
  // The ellipsoid is convex: nothing facing the light is dark.
  const CameraView e = CameraView::build(HeadModel(HeadParams{}), test::frontalCalibration(200, 150, 0.7));
  const Shading el = shade(e, Pattern::point(0), leds, HeadModel(HeadParams{}));
  for (std::size_t i = 0; i < e.size(); ++i) {
    if (Eigen::Vector3d(e.nx[i], e.ny[i], e.nz[i]).dot(w) > 0.01) {
      ASSERT_GT(el.diffuse[i], 0.0f);
    }
  }
}

// The skin has texture at the scale stereo matches (a few pixels), in every
// part of the face, and it is deterministic in the seed.
TEST(Face, SkinTextureVariesAtPixelScaleAndFollowsTheSeed) {
  const auto cal = test::frontalCalibration(200, 150, 0.6);
  const CameraView a = CameraView::build(HeadModel(faceParams(3)), cal);
  const CameraView b = CameraView::build(HeadModel(faceParams(3)), cal);
  HeadParams other = faceParams(3);
  other.seed = 2;
  const CameraView c = CameraView::build(HeadModel(other), cal);
  ASSERT_EQ(a.size(), b.size());
  EXPECT_EQ(a.albedo, b.albedo);
  EXPECT_NE(a.albedo, c.albedo);
  std::map<std::uint32_t, std::size_t> at;
  for (std::size_t i = 0; i < a.size(); ++i) at[a.pixel[i]] = i;
  double sum = 0;
  int n = 0;
  for (std::size_t i = 0; i < a.size(); ++i) {
    const auto r = at.find(a.pixel[i] + 2);
    if (r == at.end()) continue;
    sum += std::abs(a.albedo[r->second] - a.albedo[i]);
    ++n;
  }
  ASSERT_GT(n, 3000);
  EXPECT_GT(sum / n, 0.01);  // mean change over 2 px, in albedo units
}

}  // namespace
}  // namespace polarig::sim
