// The rendering model, noiseless and unquantised: TECHNIQUE.md's gradient
// ratios must give back the true normal for both diffuse and specular.
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <algorithm>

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
