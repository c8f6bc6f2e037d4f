// The sim camera end to end, through BackendRegistry, Rig and the device
// wrappers as the daemon uses them, on a ManualClock.
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cstdio>
#include <fstream>
#include <thread>

#ifdef POLARIG_TEST_OPENEXR
#include <ImfChannelList.h>
#include <ImfFrameBuffer.h>
#include <ImfHeader.h>
#include <ImfInputFile.h>
#endif

#include "sim_rig.h"
#include "truth.h"

namespace polarig::sim {
namespace {

using test::SimRig;

bool waitCounter(SimRig& r, drivers::Device& d, const std::string& name, std::uint64_t value) {
  for (int i = 0; i < 500; ++i) {
    const auto c = r.counters(d);
    if (c.contains(name) && c[name].get<std::uint64_t>() >= value) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  return false;
}

double meanOver(const cv::Mat& m, const cv::Mat& mask) { return cv::mean(m, mask)[0]; }

TEST(SimCamera, CrossIsHalfDiffuseParallelAddsSpecular) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::dark(), Pattern::full()});
  const auto dark = test::toFloat(r.shoot(Pattern::dark(), Polarization::Cross)[0]);
  const auto cross = test::toFloat(r.shoot(Pattern::full(), Polarization::Cross)[0]);
  const auto par = test::toFloat(r.shoot(Pattern::full(), Polarization::Parallel)[0]);
  const auto truth = test::loadTruth(r.cam().takeAttachments(), "cam0");
  ASSERT_FALSE(truth.mask.empty());
  const double g = r.info(r.cam())["dn_per_radiance"].get<double>();
  const auto m = r.model();
  // Dark: black level plus ambient, everywhere.
  EXPECT_NEAR(cv::mean(dark)[0], m.black_level + g * 0.01, 1.0);
  // Cross - dark = g * albedo / 2; parallel - cross = g * ks (full on: a = 1).
  EXPECT_NEAR(meanOver(cross - dark, truth.mask) / (g * meanOver(truth.albedo, truth.mask) / 2), 1.0, 0.01);
  EXPECT_NEAR(meanOver(par - cross, truth.mask) / (g * meanOver(truth.specular, truth.mask)), 1.0, 0.02);
  // And per pixel, the noise is as configured: photon + read noise.
  cv::Mat diff = cross - dark - g * truth.albedo / 2;
  cv::Scalar mu, sd;
  cv::meanStdDev(diff, mu, sd, truth.mask);
  const double expected_sd = std::sqrt((g * meanOver(truth.albedo, truth.mask) / 2 + 2 * g * 0.01) / 4.0 + 2 * 4.0);
  EXPECT_NEAR(sd[0] / expected_sd, 1.0, 0.15);
  // Full parallel stays well below saturation.
  double vmax = 0;
  cv::minMaxLoc(par, nullptr, &vmax);
  EXPECT_LT(vmax, 4095.0 * 0.9);
  EXPECT_EQ(r.counters(r.cam())["shading_cache_misses"], nullptr);
}

TEST(SimCamera, GradientFramesGiveBackTheTrueNormal) {
  SimRig r(test::noiselessParams());
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  std::vector<Pattern> patterns{Pattern::dark()};
  for (int a = 0; a < 3; ++a)
    for (int s : {1, -1}) patterns.push_back(Pattern::gradient(a, s));
  r.startAll(patterns);
  cv::Mat cross[3][2], par[3][2];
  for (int a = 0; a < 3; ++a)
    for (int s = 0; s < 2; ++s) cross[a][s] = test::toFloat(r.shoot(Pattern::gradient(a, s ? -1 : 1), Polarization::Cross)[0]);
  for (int a = 0; a < 3; ++a)
    for (int s = 0; s < 2; ++s) par[a][s] = test::toFloat(r.shoot(Pattern::gradient(a, s ? -1 : 1), Polarization::Parallel)[0]);
  const auto truth = test::loadTruth(r.cam().takeAttachments(), "cam0");
  const auto cal = r.model().calibration;
  const Eigen::Matrix3d R = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(cal.rotation.data());
  std::vector<double> err_d, err_s;
  for (int y = 0; y < cal.height; ++y)
    for (int x = 0; x < cal.width; ++x) {
      if (!truth.mask.at<uchar>(y, x)) continue;
      const cv::Vec3f t = truth.normal.at<cv::Vec3f>(y, x);
      const Eigen::Vector3d n(t[2], t[1], t[0]);  // file R, G, B = x, y, z
      const Eigen::Vector3d v = -(R.transpose() * Eigen::Vector3d((x - cal.cx) / cal.fx, (y - cal.cy) / cal.fy, 1)).normalized();
      if (n.dot(v) < 0.3) continue;
      Eigen::Vector3d d, s;
      for (int a = 0; a < 3; ++a) {
        d[a] = cross[a][0].at<float>(y, x) - cross[a][1].at<float>(y, x);
        s[a] = (par[a][0].at<float>(y, x) - cross[a][0].at<float>(y, x)) -
               (par[a][1].at<float>(y, x) - cross[a][1].at<float>(y, x));
      }
      err_d.push_back(std::acos(std::clamp(d.normalized().dot(n), -1.0, 1.0)) * 180 / M_PI);
      const Eigen::Vector3d ns = (s.normalized() + v).normalized();
      err_s.push_back(std::acos(std::clamp(ns.dot(n), -1.0, 1.0)) * 180 / M_PI);
    }
  ASSERT_GT(err_d.size(), 3000u);
  std::sort(err_d.begin(), err_d.end());
  std::sort(err_s.begin(), err_s.end());
  // Only 12-bit quantisation separates these from the truth.
  EXPECT_LT(err_d[err_d.size() / 2], 0.1);
  EXPECT_LT(err_d[err_d.size() * 99 / 100], 0.3);
  EXPECT_LT(err_s[err_s.size() / 2], 0.3);
  EXPECT_LT(err_s[err_s.size() * 99 / 100], 1.0);
}

TEST(SimCamera, TriggerMidPolarizerSwitchShowsPartialSpecular) {
  SimRig r(test::noiselessParams());
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  const auto cross = test::toFloat(r.shoot(Pattern::full(), Polarization::Cross)[0]);
  const auto par = test::toFloat(r.shoot(Pattern::full(), Polarization::Parallel)[0]);
  // Back toward cross, firing a third of the way through the switch.
  ASSERT_TRUE(r.pol().moveTo(Polarization::Cross).ok());
  r.clock.advance(test::kSwitch / 3 - r.model().trigger_to_exposure_ns);
  EXPECT_FALSE(r.pol().read()->in_position);
  const auto mid = test::toFloat(r.fireAndCollect()[0]);
  const double spec = cv::sum(par - cross)[0];
  const double f = cv::sum(mid - cross)[0] / spec;
  EXPECT_GT(f, 0.05);
  EXPECT_LT(f, 0.95);
  EXPECT_NEAR(f, 2.0 / 3.0, 0.02);
  EXPECT_EQ(r.counters(r.cam())["frames_polarizer_moving"], 1);
}

TEST(SimCamera, RendersWhatWasTrueAtExposureStartNotAtReadout) {
  SimRig r(test::noiselessParams());
  ASSERT_TRUE(r.ok()) << r.build_error;
  r.startAll({Pattern::dark(), Pattern::full()});
  const auto full = test::toFloat(r.shoot(Pattern::full(), Polarization::Cross)[0]);
  ASSERT_TRUE(r.light().setPattern(Pattern::full()).ok());
  r.clock.advance(test::kSettle);
  ASSERT_TRUE(r.trig().fire().ok());
  r.clock.advance(r.model().trigger_to_exposure_ns + kMillisecond);
  // The sequencer moves on during the exposure; the frame is rendered later.
  ASSERT_TRUE(r.light().setPattern(Pattern::dark()).ok());
  ASSERT_TRUE(r.pol().moveTo(Polarization::Parallel).ok());
  r.clock.advance(r.frameDelay());
  ASSERT_TRUE(r.waitFrames(1));
  const auto f = test::toFloat(r.takeFrames()[0]);
  EXPECT_EQ(cv::norm(f - full, cv::NORM_INF), 0.0);
}

TEST(SimCamera, FrameTimesAndSequence) {
  SimRig r(nlohmann::json{{"exposure_ms", 4}, {"readout_ms", 6}, {"trigger_to_exposure_ms", 0.1}});
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  const TimeNs t0 = r.clock.now();
  auto f0 = r.fireAndCollect();
  auto f1 = r.fireAndCollect();
  ASSERT_EQ(f0.size(), 1u);
  EXPECT_EQ(f0[0].timestamp_ns, t0 + 100 * kMicrosecond);
  EXPECT_GE(f0[0].delivered_ns, t0 + 100 * kMicrosecond + 10 * kMillisecond);
  EXPECT_EQ(f0[0].sequence + 1, f1[0].sequence);
  EXPECT_EQ(f0[0].bit_depth, 12);
  EXPECT_EQ(f0[0].status, drivers::FrameStatus::Ok);
  EXPECT_EQ(f0[0].camera, "cam0");
}

TEST(SimCamera, TriggerWhileBusyIsIgnored) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  ASSERT_TRUE(r.trig().fire().ok());
  r.clock.advance(kMillisecond);
  ASSERT_TRUE(r.trig().fire().ok());  // mid exposure
  r.clock.advance(r.frameDelay());
  ASSERT_TRUE(r.waitFrames(1));
  r.settleRealTime();
  EXPECT_EQ(r.frameCount(), 1u);
  EXPECT_EQ(r.counters(r.cam())["triggers_ignored"], 1);
}

TEST(SimCamera, PoolExhaustionDropsAndCounts) {
  SimRig r(nlohmann::json::object(), 1, /*pool_frames=*/2);
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  for (int i = 0; i < 4; ++i) {
    ASSERT_TRUE(r.trig().fire().ok());
    r.clock.advance(r.frameDelay());
    ASSERT_TRUE(waitCounter(r, r.cam(), "triggers_accepted", static_cast<std::uint64_t>(i + 1)));
    if (i < 2) ASSERT_TRUE(r.waitFrames(static_cast<std::size_t>(i + 1)));
    else ASSERT_TRUE(waitCounter(r, r.cam(), "frames_dropped_no_buffer", static_cast<std::uint64_t>(i - 1)));
  }
  EXPECT_EQ(r.frameCount(), 2u);  // both held by the test, so the pool is empty
  EXPECT_EQ(r.counters(r.cam())["frames_dropped_no_buffer"], 2);
  r.takeFrames();  // releases the buffers
  EXPECT_EQ(r.fireAndCollect().size(), 1u);
}

TEST(SimCamera, TruthFilesReadBackWithRedAsX) {
  SimRig r;
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  const auto files = r.cam().takeAttachments();
  ASSERT_EQ(files.size(), 7u);  // normal, albedo x 2, mask, position, depth, camera.json
  const auto t = test::loadTruth(files, "cam0");
  ASSERT_EQ(t.normal.type(), CV_32FC3);
  ASSERT_EQ(t.albedo.type(), CV_32FC1);
  ASSERT_EQ(t.specular.type(), CV_32FC1);
  ASSERT_EQ(t.mask.type(), CV_8UC1);
  const int w = t.normal.cols, h = t.normal.rows;
  // Right of the image (rig +x as the frontal camera sees it): x > 0; top: y > 0.
  const cv::Vec3f right = t.normal.at<cv::Vec3f>(h / 2, w * 13 / 20);
  const cv::Vec3f top = t.normal.at<cv::Vec3f>(h / 5, w / 2);
  EXPECT_GT(right[2], 0.3f);  // OpenCV's R (channel 2) = x
  EXPECT_GT(top[1], 0.3f);
  EXPECT_EQ(t.mask.at<uchar>(h / 2, w / 2), 255);
  EXPECT_EQ(t.mask.at<uchar>(0, 0), 0);
  EXPECT_EQ(t.normal.at<cv::Vec3f>(0, 0), cv::Vec3f(0, 0, 0));
  EXPECT_NEAR(cv::norm(t.normal.at<cv::Vec3f>(h / 2, w / 2)), 1.0, 1e-5);
#ifdef POLARIG_TEST_OPENEXR
  // Independently of OpenCV's channel order: the file's channel named R is x.
  const std::string path = ::testing::TempDir() + "/sim_truth_normal.exr";
  {
    std::ofstream out(path, std::ios::binary);
    out << t.files.at("truth/cam0/normal.exr");
  }
  Imf::InputFile in(path.c_str());
  ASSERT_NE(in.header().channels().findChannel("R"), nullptr);
  const Imath::Box2i dw = in.header().dataWindow();
  const int fw = dw.max.x - dw.min.x + 1, fh = dw.max.y - dw.min.y + 1;
  ASSERT_EQ(fw, w);
  ASSERT_EQ(fh, h);
  std::vector<float> red(static_cast<std::size_t>(fw * fh));
  Imf::FrameBuffer fb;
  fb.insert("R", Imf::Slice(Imf::FLOAT, reinterpret_cast<char*>(red.data()), sizeof(float),
                            sizeof(float) * static_cast<std::size_t>(fw)));
  in.setFrameBuffer(fb);
  in.readPixels(dw.min.y, dw.max.y);
  EXPECT_FLOAT_EQ(red[static_cast<std::size_t>(h / 2 * w + w * 13 / 20)], right[2]);
  std::remove(path.c_str());
#endif
}

TEST(SimCamera, TwoCamerasRenderAMegapixelInParallel) {
  // A 1-MP pair: each renders on its own acquisition thread.
  SimRig r(nlohmann::json::object(), 2, 4, {}, {}, {}, test::frontalCalibration(1024, 1024));
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  std::vector<drivers::Frame> frames;
  double best_ms = 1e9;
  std::uint64_t before = 0;
  for (int i = 0; i < 3; ++i) {
    frames = r.shoot(Pattern::full(), Polarization::Parallel);
    const auto us = r.counters(r.cam(0))["render_us_total"].get<std::uint64_t>();
    best_ms = std::min(best_ms, static_cast<double>(us - before) / 1000.0);
    before = us;
  }
  ASSERT_EQ(frames.size(), 2u);
  EXPECT_EQ(frames[0].camera, "cam0");
  EXPECT_EQ(frames[1].camera, "cam1");
  std::printf("1-MP physical render: %.2f ms (best of 3)\n", best_ms);
  EXPECT_LT(best_ms, 100.0);  // a few ms normally; loose for loaded machines
  // Two cameras with different seeds see the same scene but different noise.
  const auto a = test::toFloat(frames[0]), b = test::toFloat(frames[1]);
  EXPECT_NEAR(cv::mean(a)[0], cv::mean(b)[0], 1.0);
  EXPECT_GT(cv::norm(a - b), 0.0);
}

TEST(SimCamera, TestPatternModeIsCheapAndHasNoTruth) {
  SimRig r({{"render", "test_pattern"}}, 1, 4, {}, {}, {}, test::frontalCalibration(640, 480));
  ASSERT_TRUE(r.build_error.empty()) << r.build_error;
  r.startAll({Pattern::full()});
  const auto f = r.fireAndCollect();
  ASSERT_EQ(f.size(), 1u);
  double vmax = 0;
  cv::minMaxLoc(test::toFloat(f[0]), nullptr, &vmax);
  EXPECT_LE(vmax, 4095.0);
  EXPECT_TRUE(r.cam().takeAttachments().empty());
}

TEST(SimCamera, BadParamsAreRejectedWithTheField) {
  SimRig r(nlohmann::json{{"render", "raytraced"}});
  EXPECT_NE(r.build_error.find("render"), std::string::npos) << r.build_error;
  SimRig r2(nlohmann::json{{"exposure_ms", "five"}});
  EXPECT_NE(r2.build_error.find("exposure_ms"), std::string::npos) << r2.build_error;
  SimRig r3(nlohmann::json{{"faults", {{"stuck", 1}}}});
  EXPECT_NE(r3.build_error.find("does not apply to a camera"), std::string::npos) << r3.build_error;
}

}  // namespace
}  // namespace polarig::sim
