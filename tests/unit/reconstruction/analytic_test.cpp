// Analytic sphere cases, every protocol form, a camera 30 degrees off the
// front: the maps must match the sphere's normals and albedo.
#include <gtest/gtest.h>

#include "sphere.h"

namespace polarig::recontest {
namespace {

using reconstruction::ReconOptions;
using reconstruction::reconstructCamera;

struct Case {
  const char* name;
  std::vector<ShotDef> defs;
  bool specular;
};

std::vector<Vec3> testLeds() {
  // 0-4: in front, spread; directions need not be unit (normalised on use).
  return {{0.5, 0.5, 0.8}, {0.8, -0.1, 0.6}, {-0.2, -0.5, 0.9}, {-0.4, 0.3, 0.85}, {0.3, 0.0, 1.0}};
}

void check(const Case& c, const CameraInfo& cam, double max_mean_deg) {
  Truth truth;
  Scene scene;
  const auto leds = testLeds();
  const auto shots = render(cam, c.defs, leds, scene, &truth);
  auto r = reconstructCamera(cam, shots, leds, ReconOptions{});
  ASSERT_TRUE(r.ok()) << c.name << ": " << r.error().message;
  const auto& maps = r.value();
  const Score d = angularError(maps.normal_diffuse, truth.normal, maps.mask, truth.mask);
  EXPECT_GT(d.pixels, 5000u) << c.name;
  EXPECT_LT(d.mean_deg, max_mean_deg) << c.name << " diffuse, max " << d.max_deg;
  const double cv = ratioCv(maps.albedo_diffuse, truth.albedo, maps.mask, truth.mask);
  EXPECT_LT(cv, 0.01) << c.name << " albedo";
  if (c.specular) {
    ASSERT_FALSE(maps.normal_specular.empty()) << c.name;
    const Score s = angularError(maps.normal_specular, truth.normal, maps.mask, truth.mask);
    EXPECT_LT(s.mean_deg, max_mean_deg) << c.name << " specular, max " << s.max_deg;
  } else {
    EXPECT_TRUE(maps.normal_specular.empty()) << c.name;
    EXPECT_TRUE(maps.info["skipped"].contains("normal_specular")) << c.name;
  }
  std::printf("%-28s diffuse %.3f deg, albedo cv %.4f, valid %zu px\n", c.name, d.mean_deg, cv, d.pixels);
}

CameraInfo offAxis() { return lookAtCamera("cam0", 320, 240, 1400, 30, 10, 1.0); }

TEST(Analytic, Gradient15WithDark) { check({"15-shot", protocol15(), true}, offAxis(), 0.3); }

TEST(Analytic, Gradient15WithoutDark) {
  auto defs = protocol15();
  defs.erase(defs.begin());
  check({"14-shot, no dark", defs, true}, offAxis(), 0.3);
}

TEST(Analytic, Gradient8WithoutDark) { check({"8-shot", protocol8(), true}, offAxis(), 0.3); }

TEST(Analytic, Gradient8WithDark) {
  auto defs = protocol8();
  defs.insert(defs.begin(), {"dark", "cross"});
  check({"8-shot + dark", defs, true}, offAxis(), 0.3);
}

TEST(Analytic, ComplementsOnlyNoFull) {
  std::vector<ShotDef> defs;
  for (const char* pol : {"cross", "parallel"})
    for (const char* p : {"x+", "x-", "y+", "y-", "z+", "z-"}) defs.push_back({p, pol});
  check({"complements, no full", defs, true}, offAxis(), 0.3);
}

TEST(Analytic, CrossOnlyGradients) {
  std::vector<ShotDef> defs{{"dark", "cross"}, {"full", "cross"}, {"x+", "cross"}, {"y-", "cross"}, {"z+", "cross"}};
  check({"cross only, mixed signs", defs, false}, offAxis(), 0.3);
}

TEST(Analytic, ThreePointLights) {
  check({"3 point lights", {{"point:0", "cross"}, {"point:1", "cross"}, {"point:2", "cross"}}, false}, offAxis(),
        0.3);
}

TEST(Analytic, FivePointLightsWithDark) {
  std::vector<ShotDef> defs{{"dark", "cross"}};
  for (int i = 0; i < 5; ++i) defs.push_back({"point:" + std::to_string(i), "cross"});
  check({"5 point lights + dark", defs, false}, offAxis(), 0.3);
}

TEST(Analytic, FrontalCameraToo) { check({"15-shot frontal", protocol15(), true}, lookAtCamera("cam0", 320, 240, 1400, 0, 0, 1.0), 0.3); }

TEST(Analytic, NoMapPossibleIsAnError) {
  const CameraInfo cam = offAxis();
  const auto leds = testLeds();
  const auto shots = render(cam, {{"dark", "cross"}, {"x+", "cross"}, {"y+", "cross"}}, leds, Scene{});
  auto r = reconstructCamera(cam, shots, leds, ReconOptions{});
  ASSERT_FALSE(r.ok());
  EXPECT_NE(r.error().message.find("protocol has no full-on or complement pair under cross"), std::string::npos)
      << r.error().message;
  const auto two = render(cam, {{"point:0", "cross"}, {"point:1", "cross"}}, leds, Scene{});
  auto r2 = reconstructCamera(cam, two, leds, ReconOptions{});
  ASSERT_FALSE(r2.ok());
  EXPECT_NE(r2.error().message.find("only 2 point light(s)"), std::string::npos) << r2.error().message;
}

TEST(Analytic, MotionScoreFlagsAMovedShot) {
  const CameraInfo cam = offAxis();
  const auto leds = testLeds();
  auto shots = render(cam, protocol15(), leds, Scene{});
  auto ok = reconstructCamera(cam, shots, leds, ReconOptions{});
  ASSERT_TRUE(ok.ok());
  EXPECT_LT(ok.value().info["metrics"]["motion"]["score"].get<double>(), 0.005);
  EXPECT_FALSE(ok.value().info["metrics"]["retake_advised"].get<bool>());
  // The subject moved 12 pixels (about 4 mm on a face at the sim rig's scale) before x- under cross.
  cv::Mat moved = cv::Mat::zeros(shots[3].image.size(), shots[3].image.type()) + cv::Scalar(64 + 30);
  shots[3].image(cv::Rect(0, 0, cam.width - 12, cam.height)).copyTo(moved(cv::Rect(12, 0, cam.width - 12, cam.height)));
  shots[3].image = moved;
  auto bad = reconstructCamera(cam, shots, leds, ReconOptions{});
  ASSERT_TRUE(bad.ok());
  const auto& m = bad.value().info["metrics"];
  EXPECT_GT(m["motion"]["axes"]["x/cross"].get<double>(), 0.02) << m.dump();
  EXPECT_LT(m["motion"]["axes"]["y/cross"].get<double>(), 0.005) << m.dump();
  ASSERT_TRUE(m["retake_advised"].get<bool>());
  ASSERT_FALSE(m["reasons"].empty());
  EXPECT_NE(m["reasons"][0].get<std::string>().find("motion"), std::string::npos);
}

TEST(Analytic, SaturationIsMasked) {
  const CameraInfo cam = offAxis();
  const auto leds = testLeds();
  Scene hot;
  hot.gain = 9000;  // full-on parallel clips on the bright side
  const auto shots = render(cam, protocol15(), leds, hot);
  auto r = reconstructCamera(cam, shots, leds, ReconOptions{});
  ASSERT_TRUE(r.ok());
  EXPECT_GT(r.value().info["metrics"]["saturated_fraction"].get<double>(), 0.01);
  for (int y = 0; y < cam.height; ++y)
    for (int x = 0; x < cam.width; ++x)
      for (const auto& s : shots) {
        if (s.image.at<std::uint16_t>(y, x) >= 4095) {
          ASSERT_EQ(r.value().mask.at<std::uint8_t>(y, x), 0);
        }
      }
}

// Without a dark shot the ambient level is estimated, and its photons are
// noise too: background that sees only ambient light must not count as
// "parallel below cross beyond noise" (it did: 1.5 % of the sim's frame).
TEST(Analytic, AmbientNoiseIsNotSpecularNegative) {
  const CameraInfo cam = offAxis();
  const auto leds = testLeds();
  Scene noisy;
  noisy.ambient = 0.016;  // ~48 DN of stray light, the sim rig's level
  noisy.noise_scale = 1;
  const auto shots = render(cam, protocol8(), leds, noisy);
  auto r = reconstructCamera(cam, shots, leds, ReconOptions{});
  ASSERT_TRUE(r.ok()) << r.error().message;
  const auto& info = r.value().info;
  EXPECT_EQ(info["parameters"]["ambient_source"], "background pixels") << info["parameters"].dump();
  // 4 sigma on Gaussian noise: about 3e-5 of the background by chance.
  EXPECT_LT(info["metrics"]["specular_negative_fraction"].get<double>(), 1e-3) << info["metrics"].dump();
}

}  // namespace
}  // namespace polarig::recontest
