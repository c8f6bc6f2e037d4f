// A rig config that names a calibration file (SESSION_FORMAT.md 1.1): every
// take copies its cameras' calibration into take.json, and a file that does
// not fit the cameras fails the take's start naming the file and camera.
#include <gtest/gtest.h>

#include "daemon_fixture.h"

namespace polarig::simtest {
namespace {

class CalibratedRig : public ::testing::Test {
 protected:
  void SetUp() override { dir_ = makeTempDir(); }
  void TearDown() override {
    if (daemon_) {
      EXPECT_EQ(daemon_->stop(), 0) << daemon_->logText();
    }
    fs::remove_all(dir_);
  }

  // The embedded sim rig (no background reconstruction) naming `cal`.
  void start(const json& cal) {
    json rig = readJson(POLARIG_SIM_RIG_CONFIG);
    rig["calibration"] = "calibration.json";  // relative to the config
    rig["reconstruction"] = {{"after_take", false}};
    std::ofstream(dir_ / "rig.json") << rig.dump(2);
    std::ofstream(dir_ / "calibration.json") << cal.dump(2);
    daemon_ = std::make_unique<Daemon>(dir_);
    daemon_->start({"--config", (dir_ / "rig.json").string()});
  }

  // A calibration file of the rig's own cameras, with some distortion.
  static json calibration(int width0) {
    const json rig = readJson(POLARIG_SIM_RIG_CONFIG);
    json cams = json::array();
    for (const json& d : rig.at("devices")) {
      if (d.value("kind", "") != "camera") continue;
      const json& k = d.at("calibration");
      cams.push_back({{"id", d.at("id")}, {"width", cams.empty() ? width0 : k.at("width").get<int>()},
                      {"height", k.at("height")},
                      {"intrinsics", {{"fx", k.at("fx").get<double>() + 1.5}, {"fy", k.at("fy")}, {"cx", k.at("cx")},
                                      {"cy", k.at("cy")}}},
                      {"distortion", {-0.01, 0.002, 0.0001, -0.0001, 0.0}},
                      {"rotation", k.at("rotation")}, {"translation", k.at("translation")},
                      {"rms_px", 0.1}, {"views", 12}});
    }
    return {{"format", "polarig.calibration/1"}, {"id", "fnv1a64:00000000deadbeef"}, {"cameras", cams}};
  }

  fs::path dir_;
  std::unique_ptr<Daemon> daemon_;
};

TEST_F(CalibratedRig, EveryTakeCarriesTheCalibration) {
  start(calibration(1024));
  Conn c(daemon_->socket());
  c.ok("session.open", {{"subject", "emily"}, {"operator", "test"}});
  const std::string id =
      c.ok("capture.start", {{"expression", "neutral"}, {"protocol", "polarized-gradient-8"}}).at("take_id");
  const json r = c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 30}}, 35000);
  ASSERT_EQ(r.at("status"), "complete") << r.dump();
  const json m = readJson(fs::path(r.at("path").get<std::string>()) / "take.json");
  EXPECT_EQ(m.at("calibration").at("id"), "fnv1a64:00000000deadbeef");
  EXPECT_EQ(m.at("calibration").at("file"), (dir_ / "calibration.json").string());
  const json cal = calibration(1024);
  for (std::size_t i = 0; i < 2; ++i) {
    const json& cam = m.at("cameras")[i];
    EXPECT_EQ(cam.at("distortion"), cal.at("cameras")[i].at("distortion")) << cam.dump();
    EXPECT_EQ(cam.at("intrinsics").at("fx"), cal.at("cameras")[i].at("intrinsics").at("fx"));
  }
}

TEST_F(CalibratedRig, ACalibrationOfAnotherSizeFailsTheStartNamingIt) {
  start(calibration(2048));
  Conn c(daemon_->socket());
  c.ok("session.open", {{"subject", "emily"}, {"operator", "test"}});
  const json e = c.err("capture.start", {{"expression", "neutral"}});
  EXPECT_NE(e.at("message").get<std::string>().find("calibration.json: camera cam0 was calibrated at 2048x768, it now "
                                                     "gives 1024x768"),
            std::string::npos)
      << e.dump();
}

}  // namespace
}  // namespace polarig::simtest
