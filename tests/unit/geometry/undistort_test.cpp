// Pixels to rays through the lens: the undistortion grid against OpenCV's
// forward model, and the specular view vectors of the reconstruction core
// with a distorted camera (SESSION_FORMAT.md 1.1: everything that maps pixels
// to rays undistorts).
#include <gtest/gtest.h>

#include <opencv2/calib3d.hpp>

#include "../reconstruction/sphere.h"
#include "polarig/reconstruction/undistort.h"

namespace polarig::recontest {
namespace {

TEST(Undistort, GridInvertsOpenCvsDistortion) {
  const std::array<double, 5> d{-0.21, 0.12, 0.0011, -0.0007, -0.03};
  const int w = 640, h = 480;
  const double fx = 700, fy = 702, cx = 321.4, cy = 238.9;
  const cv::Mat grid = reconstruction::undistortedGrid(w, h, fx, fy, cx, cy, d);
  // Project the grid's rays forward through the lens: they land on their pixels.
  std::vector<cv::Point3d> pts;
  std::vector<cv::Point2d> pix;
  for (int y = 0; y < h; y += 7)
    for (int x = 0; x < w; x += 5) {
      const cv::Vec2f g = grid.at<cv::Vec2f>(y, x);
      pts.emplace_back(g[0], g[1], 1.0);
      pix.emplace_back(x, y);
    }
  std::vector<cv::Point2d> proj;
  const cv::Matx33d K(fx, 0, cx, 0, fy, cy, 0, 0, 1);
  cv::projectPoints(pts, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), K, cv::Mat(1, 5, CV_64F, const_cast<double*>(d.data())),
                    proj);
  double worst = 0;
  for (std::size_t i = 0; i < pts.size(); ++i) worst = std::max(worst, cv::norm(proj[i] - pix[i]));
  EXPECT_LT(worst, 0.01) << "pixels";
  // Without distortion: the pinhole's exact formula.
  const cv::Mat pin = reconstruction::undistortedGrid(w, h, fx, fy, cx, cy, {0, 0, 0, 0, 0});
  EXPECT_FLOAT_EQ(pin.at<cv::Vec2f>(17, 33)[0], static_cast<float>((33 - cx) / fx));
  EXPECT_FLOAT_EQ(pin.at<cv::Vec2f>(17, 33)[1], static_cast<float>((17 - cy) / fy));
}

TEST(Undistort, SpecularNormalsUseTheLens) {
  // A sphere seen through a strongly distorted lens, no noise: with the
  // distortion in take.json the half vectors are right; ignoring it bends
  // them by the ray's error toward the image corners.
  CameraInfo cam = lookAtCamera("cam0", 240, 180, 230, 20, 5, 0.25);
  cam.distortion = {-0.25, 0.08, 0.001, -0.001, 0.0};
  Truth truth;
  const auto shots = render(cam, protocol15(), {}, Scene{}, &truth);
  reconstruction::ReconOptions o;
  o.specular_normal_sigma_px = 0;
  o.diffuse_normal_sigma_px = 0;
  auto with = reconstruction::reconstructCamera(cam, shots, {}, o);
  ASSERT_TRUE(with.ok()) << with.error().message;
  CameraInfo pinhole = cam;
  pinhole.distortion = {0, 0, 0, 0, 0};
  auto without = reconstruction::reconstructCamera(pinhole, shots, {}, o);
  ASSERT_TRUE(without.ok());
  const Score a = angularError(with->normal_specular, truth.normal, with->mask, truth.mask);
  const Score b = angularError(without->normal_specular, truth.normal, without->mask, truth.mask);
  std::printf("specular mean error: with the lens %.3f deg, as a pinhole %.3f deg\n", a.mean_deg, b.mean_deg);
  EXPECT_LT(a.mean_deg, 0.3);
  EXPECT_GT(b.mean_deg, 2 * a.mean_deg);
}

}  // namespace
}  // namespace polarig::recontest
