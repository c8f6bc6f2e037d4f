// The skin options of the sim head (sim/README.md "Skin"): off by default,
// a real displacement (the truth normals are the normals of the surface the
// truth positions lie on), the diffuse normal blurred, the exponent varying,
// the truth files and the sensor presets through the sim camera.
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "polarig/common/clock.h"
#include "polarig/sim/devices.h"
#include "polarig/sim/scene.h"
#include "polarig/sim/world.h"
#include "truth.h"

namespace polarig::sim {
namespace {

// A camera on +z at 0.3 m with 0.02 mm pixels: fine enough to resolve the
// pores and wrinkles by finite differences of the truth positions.
drivers::CameraCalibration closeUp(int w, int h, double fx) {
  drivers::CameraCalibration c;
  c.width = w;
  c.height = h;
  c.fx = c.fy = fx;
  c.cx = (w - 1) / 2.0;
  c.cy = (h - 1) / 2.0;
  c.rotation = {1, 0, 0, 0, -1, 0, 0, 0, -1};
  c.translation = {0, 0, 0.3};
  return c;
}

TEST(SimSkin, OffByDefaultAndParsed) {
  ManualClock clock(0);
  World plain(clock, {});
  EXPECT_FALSE(plain.head().skin.enabled);
  World on(clock, {}, {{"head", {{"skin", true}}}});
  EXPECT_TRUE(on.head().skin.enabled);
  World tuned(clock, {}, {{"head", {{"skin", {{"wrinkle_um", 30}, {"wrinkle_mm", {0.5, 1.5}}, {"subsurface_mm", 0}}}}}});
  EXPECT_TRUE(tuned.head().skin.enabled);
  EXPECT_EQ(tuned.head().skin.wrinkle_um, 30);
  EXPECT_EQ(tuned.head().skin.wrinkle_min_mm, 0.5);
  EXPECT_EQ(tuned.head().skin.subsurface_mm, 0);
  auto message = [&](const nlohmann::json& skin) {
    try {
      World w(clock, {}, {{"head", {{"skin", skin}}}});
    } catch (const std::invalid_argument& e) {
      return std::string(e.what());
    }
    return std::string("accepted");
  };
  EXPECT_NE(message({{"wrinkle_nm", 3}}).find("sim.head.skin.wrinkle_nm is not a skin option"), std::string::npos);
  EXPECT_NE(message({{"wrinkle_mm", {2, 1}}}).find("sim.head.skin.wrinkle_mm"), std::string::npos);
  EXPECT_NE(message({{"pore_depth_um", -1}}).find("sim.head.skin.pore_depth_um"), std::string::npos);
  EXPECT_NE(message({{"pore_radius_mm", 0.5}}).find("pore_radius_mm must be at most a third"), std::string::npos);
  EXPECT_NE(message("yes").find("sim.head.skin must be"), std::string::npos);
}

TEST(SimSkin, DefaultHeadIsUntouched) {
  // The skin fields exist but the plain head renders as before: diffuse
  // normal = normal, one exponent, no skin arrays in the view.
  HeadParams hp;
  const HeadModel head(hp);
  const CameraView v = CameraView::build(head, closeUp(32, 24, 400));
  ASSERT_GT(v.size(), 0u);
  EXPECT_TRUE(v.dnx.empty());
  EXPECT_TRUE(v.exponent.empty());
  const SurfaceSample s = head.sample({v.px[0], v.py[0], v.pz[0]});
  EXPECT_EQ(s.normal, s.diffuse_normal);
  EXPECT_EQ(s.exponent, hp.specular_exponent);
}

TEST(SimSkin, TruthNormalsAreThoseOfTheTruthSurface) {
  HeadParams hp;
  hp.skin.enabled = true;
  hp.supersample = 1;  // point samples: the normal is that of the centre ray's hit
  const HeadModel head(hp);
  const drivers::CameraCalibration cal = closeUp(200, 150, 15000);  // 0.02 mm per pixel
  const CameraView v = CameraView::build(head, cal);
  ASSERT_EQ(v.size(), static_cast<std::size_t>(cal.width * cal.height));
  auto at = [&](int x, int y) {
    const std::size_t i = static_cast<std::size_t>(y * cal.width + x);
    return Eigen::Vector3d(v.px[i], v.py[i], v.pz[i]);
  };
  // Normals of the positions (cross product of central differences) against
  // the truth normals, and the relief's own tilt for scale.
  double err = 0, tilt = 0, blur = 0;
  int n = 0;
  for (int y = 1; y + 1 < cal.height; ++y)
    for (int x = 1; x + 1 < cal.width; ++x) {
      const Eigen::Vector3d dx = at(x + 1, y) - at(x - 1, y), dy = at(x, y + 1) - at(x, y - 1);
      Eigen::Vector3d geo = dy.cross(dx).normalized();
      const std::size_t i = static_cast<std::size_t>(y * cal.width + x);
      const Eigen::Vector3d truth(v.nx[i], v.ny[i], v.nz[i]), diffuse(v.dnx[i], v.dny[i], v.dnz[i]);
      if (geo.dot(truth) < 0) geo = -geo;
      const Eigen::Vector3d shape = at(x, y).normalized();  // about the ellipsoid's normal at the front
      err += std::acos(std::clamp(geo.dot(truth), -1.0, 1.0));
      tilt += std::acos(std::clamp(shape.dot(truth), -1.0, 1.0));
      blur += std::acos(std::clamp(diffuse.dot(truth), -1.0, 1.0));
      ++n;
    }
  const double deg = 180 / M_PI / n;
  std::printf("skin close-up: truth vs position normals %.3f deg mean; relief tilt %.2f deg; diffuse vs specular %.2f deg\n",
              err * deg, tilt * deg, blur * deg);
  EXPECT_GT(tilt * deg, 3.0);        // the relief is there
  EXPECT_LT(err * deg, 0.1 * tilt * deg);  // and the positions carry it
  EXPECT_GT(blur * deg, 1.0);        // the diffuse normal is the blurred one
  for (float m : v.exponent) ASSERT_TRUE(m >= hp.skin.specular_exponent_min - 1e-3 && m <= hp.skin.specular_exponent_max + 1e-3);
}

TEST(SimSkin, CameraWritesBothTruthsAndTheStillsPresetHasFourTimesTheRange) {
  ManualClock clock(0);
  auto world = std::make_shared<World>(clock, std::vector<Vec3>{},
                                       nlohmann::json{{"head", {{"skin", {{"subsurface_mm", 0.5}}}}}});
  drivers::DeviceConfig c;
  c.id = "cam0";
  c.kind = drivers::DeviceKind::Camera;
  c.backend = "sim";
  c.where = "test: cam0";
  c.calibration = closeUp(48, 36, 300);
  c.params = {{"sensor", "stills-14bit"}};
  auto cam = makeSimCamera(world, c);
  ASSERT_TRUE(cam.ok()) << cam.error().message;
  EXPECT_EQ(cam.value()->model().bit_depth, 14);
  EXPECT_EQ(cam.value()->info()["sensor"], "stills-14bit");
  EXPECT_EQ(cam.value()->info()["electrons_per_dn"], 4.0);
  ASSERT_TRUE(cam.value()->open().ok());
  const auto files = cam.value()->takeAttachments();
  const auto truth = test::loadTruth(files, "cam0");
  ASSERT_TRUE(truth.files.count("truth/cam0/normal_diffuse.exr"));
  ASSERT_TRUE(truth.files.count("truth/cam0/specular_exponent.exr"));
  const cv::Mat m = test::decode(truth.files.at("truth/cam0/specular_exponent.exr"));
  double lo = 0, hi = 0;
  cv::minMaxLoc(m, &lo, &hi, nullptr, nullptr, truth.mask);
  EXPECT_GE(lo, 15 - 1e-3);
  EXPECT_LE(hi, 80 + 1e-3);
  cam.value()->close();

  c.params = {{"sensor", "dslr"}};
  auto bad = makeSimCamera(world, c);
  ASSERT_FALSE(bad.ok());
  EXPECT_NE(bad.error().message.find("sensor must be"), std::string::npos);
  c.params = {{"sensor", "stills-14bit"}, {"bit_depth", 12}};  // the camera's own key wins
  auto mixed = makeSimCamera(world, c);
  ASSERT_TRUE(mixed.ok());
  EXPECT_EQ(mixed.value()->model().bit_depth, 12);
}

}  // namespace
}  // namespace polarig::sim
