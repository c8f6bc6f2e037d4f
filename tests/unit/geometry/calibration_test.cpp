// The ChArUco rig calibration: the joint solve on projected corners with known
// truth, then detection and the whole calibrateTake on rendered board images
// written as a take, and its errors (one line naming the camera or shot).
#include <gtest/gtest.h>
#include <stdlib.h>
#include <sys/wait.h>

#include <array>
#include <cstdio>

#include "synthetic_rig.h"

namespace polarig::geotest {
namespace {

using geometry::CameraViews;
using geometry::SolveOptions;

// Runs `polarig ARGS`, returns {exit status, stdout + stderr}.
std::pair<int, std::string> runCli(const std::string& args) {
  const std::string cmd = std::string(POLARIG_CLI_BINARY) + " " + args + " 2>&1";
  FILE* p = ::popen(cmd.c_str(), "r");
  std::string out;
  std::array<char, 512> buf{};
  while (std::fgets(buf.data(), buf.size(), p)) out += buf.data();
  const int st = ::pclose(p);
  return {WIFEXITED(st) ? WEXITSTATUS(st) : -1, out};
}

double angleDeg(const cv::Matx33d& a, const cv::Matx33d& b) {
  const cv::Matx33d d = a * b.t();
  const double c = std::clamp((cv::trace(d) - 1) / 2, -1.0, 1.0);
  return std::acos(c) * 180 / CV_PI;
}

std::vector<CameraModel> testCameras() {
  const std::array<double, 5> d0{-0.12, 0.09, 0.0006, -0.0004, -0.03}, d1{-0.08, 0.05, -0.0003, 0.0005, 0.0};
  return {lookAt("cam0", 1024, 768, 1900, {0.12, 0.02, 0.75}, {0, 0, 0}, d0),
          lookAt("cam1", 1024, 768, 1850, {-0.14, 0.04, 0.72}, {0, 0, 0}, d1)};
}

void expectMatches(const geometry::CameraCalibration& got, const CameraModel& truth) {
  SCOPED_TRACE(truth.id);
  EXPECT_LT(std::abs(got.model.fx / truth.fx - 1), 0.002);
  EXPECT_LT(std::abs(got.model.fy / truth.fy - 1), 0.002);
  EXPECT_LT(std::abs(got.model.cx - truth.cx), 1.0);
  EXPECT_LT(std::abs(got.model.cy - truth.cy), 1.0);
  EXPECT_LT(cv::norm(got.model.centre() - truth.centre()), 0.5e-3);
  EXPECT_LT(angleDeg(got.model.R, truth.R), 0.05);
}

TEST(Calibration, JointSolveRecoversTheRigFromNoisyCorners) {
  const BoardSpec b = testBoard();
  const auto truth = testCameras();
  const auto poses = boardPoses(b, 30);
  std::mt19937 rng(3);
  std::vector<CameraViews> views;
  for (const CameraModel& c : truth) {
    CameraViews v{c.id, c.width, c.height, {}};
    for (std::size_t s = 0; s < poses.size(); ++s)
      v.views.push_back(projectBoard(b, c, poses[s], static_cast<int>(s), 0.1, rng));
    views.push_back(v);
  }
  auto r = geometry::solveRig(b, views, SolveOptions{});
  ASSERT_TRUE(r.ok()) << r.error().message;
  ASSERT_EQ(r->cameras.size(), 2u);
  for (std::size_t c = 0; c < truth.size(); ++c) {
    expectMatches(r->cameras[c], truth[c]);
    EXPECT_LT(r->cameras[c].rms_px, 0.2);  // the noise is 0.1 px per axis: 0.14 px RMS
    EXPECT_GT(r->cameras[c].rms_px, 0.08);
    std::printf("%s: rms %.3f px (alone %.3f), fx err %.4f %%, centre err %.3f mm, rotation err %.4f deg\n",
                truth[c].id.c_str(), r->cameras[c].rms_px, r->cameras[c].single_rms_px,
                100 * (r->cameras[c].model.fx / truth[c].fx - 1),
                1e3 * cv::norm(r->cameras[c].model.centre() - truth[c].centre()),
                angleDeg(r->cameras[c].model.R, truth[c].R));
  }
}

TEST(Calibration, JointSolveIsMoreAccurateThanChainingOneShot) {
  // A pose chained through one shot carries that shot's noise; the joint
  // solve uses every view both cameras share. Compare the baseline (cam1's
  // centre relative to cam0's, what stereo needs) with the one chained
  // through the reference shot from each camera's own calibration.
  const BoardSpec b = testBoard();
  const auto truth = testCameras();
  const auto poses = boardPoses(b, 20, 11);
  std::mt19937 rng(5);
  std::vector<CameraViews> views;
  for (const CameraModel& c : truth) {
    CameraViews v{c.id, c.width, c.height, {}};
    for (std::size_t s = 0; s < poses.size(); ++s)
      v.views.push_back(projectBoard(b, c, poses[s], static_cast<int>(s), 0.3, rng));
    views.push_back(v);
  }
  SolveOptions no_refine;
  no_refine.max_iterations = 0;
  auto init = geometry::solveRig(b, views, no_refine);
  auto joint = geometry::solveRig(b, views, SolveOptions{});
  ASSERT_TRUE(init.ok() && joint.ok());
  auto baselineError = [&](const geometry::RigSolution& s) {
    const cv::Vec3d got = s.cameras[1].model.centre() - s.cameras[0].model.centre();
    return cv::norm(got - (truth[1].centre() - truth[0].centre()));
  };
  std::printf("baseline error: chained through one shot %.3f mm, joint %.3f mm; rms %.3f -> %.3f px\n",
              1e3 * baselineError(init.value()), 1e3 * baselineError(joint.value()), init->rms_px, joint->rms_px);
  EXPECT_LT(baselineError(joint.value()), baselineError(init.value()));
  EXPECT_LT(joint->rms_px, init->rms_px);
}

TEST(Calibration, ErrorsNameTheCameraOrShot) {
  const BoardSpec b = testBoard();
  const auto truth = testCameras();
  const auto poses = boardPoses(b, 8);
  std::mt19937 rng(3);
  std::vector<CameraViews> views;
  for (const CameraModel& c : truth) {
    CameraViews v{c.id, c.width, c.height, {}};
    for (std::size_t s = 0; s < poses.size(); ++s)
      v.views.push_back(projectBoard(b, c, poses[s], static_cast<int>(s), 0.1, rng));
    views.push_back(v);
  }
  {  // cam1 sees the board only twice
    auto few = views;
    few[1].views.resize(2);
    auto r = geometry::solveRig(b, few, SolveOptions{});
    ASSERT_FALSE(r.ok());
    EXPECT_NE(r.error().message.find("camera cam1: board found in 2 shot(s) (0, 1)"), std::string::npos)
        << r.error().message;
  }
  {  // cam1 sees only shots cam0 does not
    auto apart = views;
    for (auto& v : apart[1].views) v.shot += 100;
    auto r = geometry::solveRig(b, apart, SolveOptions{});
    ASSERT_FALSE(r.ok());
    EXPECT_NE(r.error().message.find("camera cam1 never sees the board in a shot that a calibrated camera sees"),
              std::string::npos)
        << r.error().message;
  }
  {
    SolveOptions o;
    o.reference_shot = 42;
    auto r = geometry::solveRig(b, views, o);
    ASSERT_FALSE(r.ok());
    EXPECT_NE(r.error().message.find("reference shot 42: no camera sees the board"), std::string::npos)
        << r.error().message;
  }
}

TEST(Calibration, BoardSpecs) {
  auto a = geometry::parseBoardSpec("9x7:0.03:0.022:DICT_5X5_100");
  ASSERT_TRUE(a.ok()) << a.error().message;
  EXPECT_EQ(a->squares_x, 9);
  EXPECT_EQ(a->squares_y, 7);
  auto j = geometry::parseBoardSpec(geometry::boardToJson(a.value()).dump());
  ASSERT_TRUE(j.ok());
  EXPECT_EQ(j->dictionary, "DICT_5X5_100");
  EXPECT_FALSE(geometry::parseBoardSpec("9x7:0.03:0.04:DICT_5X5_100").ok());  // marker larger than square
  EXPECT_FALSE(geometry::parseBoardSpec("9x7:0.03:0.02:DICT_NOPE").ok());
  auto small = geometry::parseBoardSpec("21x21:0.01:0.007:DICT_4X4_50");  // 220 markers, 50 in the dictionary
  ASSERT_FALSE(small.ok());
  EXPECT_NE(small.error().message.find("has 50 markers"), std::string::npos) << small.error().message;
}

// A calibration take on disk: rendered 16-bit board images per camera per shot.
class CalibrationTake : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/polarig-geotest.XXXXXX";
    root_ = ::mkdtemp(tmpl);
    take_ = root_ / "001-calibration";
    fs::create_directories(take_);
  }
  void TearDown() override { fs::remove_all(root_); }

  void write(const std::vector<CameraModel>& cams, const std::vector<cv::Matx44d>& poses, bool with_board = true) {
    std::mt19937 rng(1);
    json cameras = json::array(), shots = json::array();
    for (const CameraModel& c : cams) {
      json j = geometry::cameraToJson(c);
      j.erase("distortion");  // what a take of an uncalibrated rig holds
      j["intrinsics"] = {{"fx", 1000}, {"fy", 1000}, {"cx", c.width / 2}, {"cy", c.height / 2}};
      j["bit_depth"] = 12;
      cameras.push_back(j);
      fs::create_directories(take_ / "frames" / c.id);
    }
    json proto = json::array();
    for (std::size_t s = 0; s < poses.size(); ++s) {
      json frames = json::array();
      char name[64];
      std::snprintf(name, sizeof name, "%02zu_full_cross.png", s);
      for (const CameraModel& c : cams) {
        const cv::Mat img = renderBoard(b_, c, poses[s], 3000, 300, 4, rng);
        const std::string rel = "frames/" + c.id + "/" + name;
        cv::imwrite((take_ / rel).string(), img);
        frames.push_back({{"camera", c.id}, {"file", rel}});
      }
      shots.push_back({{"index", s}, {"pattern", "full"}, {"polarization", "cross"}, {"frames", frames}});
      proto.push_back({{"pattern", "full"}, {"polarization", "cross"}});
    }
    json m = {{"format", "polarig.take/1"}, {"take_id", "001-calibration"}, {"status", "complete"},
              {"protocol", {{"name", "charuco-calibration"}, {"shots", proto}}}, {"cameras", cameras},
              {"shots", shots}};
    if (with_board) m["board"] = geometry::boardToJson(b_);
    std::ofstream(take_ / "take.json") << m.dump(2);
  }

  BoardSpec b_ = testBoard();
  fs::path root_, take_;
};

TEST_F(CalibrationTake, DetectsRenderedBoardsAndWritesTheFile) {
  const auto truth = testCameras();
  write(truth, boardPoses(b_, 16));
  auto r = geometry::calibrateTake(take_, {});
  ASSERT_TRUE(r.ok()) << r.error().message;
  EXPECT_EQ(r->file, take_ / "calibration.json");
  auto f = geometry::readCalibration(r->file);
  ASSERT_TRUE(f.ok()) << f.error().message;
  EXPECT_EQ(f->json.value("format", ""), "polarig.calibration/1");
  EXPECT_EQ(f->id.rfind("fnv1a64:", 0), 0u);
  ASSERT_EQ(f->cameras.size(), 2u);
  for (std::size_t c = 0; c < truth.size(); ++c) {
    const auto& got = r->solution.cameras[c];
    std::printf("%s: %d views, %d corners, rms %.3f px, fx err %.4f %%, cx err %.3f px, centre err %.3f mm, "
                "rotation err %.4f deg\n",
                got.model.id.c_str(), got.views, got.corners, got.rms_px, 100 * (got.model.fx / truth[c].fx - 1),
                got.model.cx - truth[c].cx, 1e3 * cv::norm(got.model.centre() - truth[c].centre()),
                angleDeg(got.model.R, truth[c].R));
    EXPECT_GE(got.views, 14);
    EXPECT_LT(got.rms_px, 0.3);
    expectMatches(got, truth[c]);
    EXPECT_EQ(f->cameras[c].id, truth[c].id);
    EXPECT_TRUE(f->cameras[c].has_distortion);
  }
  // The same through the command line, into another file.
  const auto [rc, out] = runCli("calibrate " + take_.string() + " --out " + (root_ / "cal.json").string());
  EXPECT_EQ(rc, 0) << out;
  EXPECT_NE(out.find("cam1: RMS reprojection 0."), std::string::npos) << out;
  EXPECT_TRUE(fs::exists(root_ / "cal.json"));
  // The rig config names it: a take's cameras get the calibration.
  json cams = json::array({{{"id", "cam0"}, {"width", 1024}, {"height", 768}}, {{"id", "cam1"}, {"width", 1024},
                                                                                  {"height", 768}}});
  auto applied = geometry::applyCalibration(f.value(), r->file.string(), cams);
  ASSERT_TRUE(applied.ok());
  EXPECT_EQ(applied->at("id"), f->id);
  EXPECT_EQ(cams[1]["distortion"].size(), 5u);
  json wrong = json::array({{{"id", "cam0"}, {"width", 2048}, {"height", 768}}});
  auto mismatch = geometry::applyCalibration(f.value(), "cal.json", wrong);
  ASSERT_FALSE(mismatch.ok());
  EXPECT_NE(mismatch.error().message.find("cal.json: camera cam0 was calibrated at 1024x768, it now gives 2048x768"),
            std::string::npos)
      << mismatch.error().message;
}

TEST(Calibration, DetectedCornersMatchTheirProjections) {
  // Detection on a rendered board against the exact projection of its
  // corners: what the solve can expect of its input.
  const BoardSpec b = testBoard();
  const auto cams = testCameras();
  const auto poses = boardPoses(b, 4, 9);
  std::mt19937 rng(2);
  double sx = 0, sy = 0, sq = 0;
  int n = 0;
  for (std::size_t s = 0; s < poses.size(); ++s) {
    const cv::Mat img = renderBoard(b, cams[0], poses[s], 3000, 300, 4, rng);
    auto v = geometry::detectBoard(img, b, 12);
    ASSERT_TRUE(v.ok());
    const auto truth = projectBoard(b, cams[0], poses[s], 0, 0.0, rng);
    EXPECT_GE(v->ids.size(), truth.ids.size() * 3 / 4) << "shot " << s;
    for (std::size_t k = 0; k < v->ids.size(); ++k)
      for (std::size_t t = 0; t < truth.ids.size(); ++t)
        if (truth.ids[t] == v->ids[k]) {
          const double dx = v->corners[k].x - truth.corners[t].x, dy = v->corners[k].y - truth.corners[t].y;
          sx += dx, sy += dy, sq += dx * dx + dy * dy, ++n;
        }
  }
  ASSERT_GT(n, 100);
  std::printf("detected corners against truth: %d corners, rms %.3f px, mean (%.3f, %.3f) px\n", n,
              std::sqrt(sq / n), sx / n, sy / n);
  EXPECT_LT(std::sqrt(sq / n), 0.15);
  EXPECT_LT(std::hypot(sx / n, sy / n), 0.05);
}

TEST_F(CalibrationTake, NoBoardAnywhereIsAnErrorAndWritesNothing) {
  auto cams = testCameras();
  auto poses = boardPoses(b_, 2);
  for (auto& p : poses) p(2, 3) += 5.0;  // behind both cameras: out of view
  write(cams, poses);
  auto r = geometry::calibrateTake(take_, {});
  ASSERT_FALSE(r.ok());
  EXPECT_NE(r.error().message.find("camera cam0: board found in 0 shot(s)"), std::string::npos) << r.error().message;
  EXPECT_FALSE(fs::exists(take_ / "calibration.json"));
}

TEST_F(CalibrationTake, MissingBoardSpecIsNamed) {
  write(testCameras(), boardPoses(b_, 1), false);
  auto r = geometry::calibrateTake(take_, {});
  ASSERT_FALSE(r.ok());
  EXPECT_NE(r.error().message.find("take.json has no \"board\": pass --board"), std::string::npos);
  const auto [rc, out] = runCli("calibrate " + take_.string());
  EXPECT_EQ(rc, 2);
  EXPECT_EQ(out, "polarig: calibrate: take.json has no \"board\": pass --board SPEC\n");
  const auto [rc2, out2] = runCli("calibrate " + take_.string() + " --board 9x7:0.03:0.05:DICT_5X5_100");
  EXPECT_EQ(rc2, 2);
  EXPECT_NE(out2.find("need 0 < marker_m < square_m"), std::string::npos) << out2;
  EXPECT_FALSE(fs::exists(take_ / "calibration.json"));
}

}  // namespace
}  // namespace polarig::geotest
