// The simulated ChArUco board, checked with OpenCV's own detector and
// calibration: every camera of the embedded rig finds the corners at every
// pose of the shipped charuco-calibration protocol, and a single-camera
// calibrateCameraCharuco on one camera's frames gives back its true focal
// length within 0.2 % (geometric exactness of board, lens and renderer).
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <cstdio>
#include <opencv2/aruco/charuco.hpp>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "polarig/sim/board.h"
#include "sim_rig.h"
#include "truth.h"

namespace polarig::sim {
namespace {

// config/protocols/charuco-calibration.json's board and shot count.
BoardSpec shippedBoard() {
  BoardSpec b;
  b.squares_x = 11;
  b.squares_y = 9;
  b.square_m = 0.018;
  b.marker_m = 0.0126;
  b.dictionary = "DICT_5X5_100";
  return b;
}
constexpr int kShots = 20;

// config/rig.sim.json's cameras (intrinsics, distortion, pose).
drivers::CameraCalibration embeddedCamera(int i) {
  drivers::CameraCalibration c;
  c.width = 1024;
  c.height = 768;
  c.fx = c.fy = 2900;
  c.cx = 511.5;
  c.cy = 383.5;
  const double s = i == 0 ? 0.173648177667 : -0.173648177667;
  c.rotation = {0.984807753012, 0, s, 0, -1, 0, s, 0, -0.984807753012};
  c.translation = {0, 0, 1};
  c.distortion = i == 0 ? std::array<double, 5>{-0.08, 0.12, 0.0004, -0.0003, 0.0}
                        : std::array<double, 5>{-0.06, 0.09, -0.0002, 0.0005, 0.0};
  return c;
}

struct Views {
  std::vector<std::vector<cv::Point2f>> corners;
  std::vector<std::vector<int>> ids;
  std::vector<int> counts;
  nlohmann::json board_truth;
};

// One calibration take of one camera: kShots full-on frames, detected.
Views shootBoard(const drivers::CameraCalibration& cal, const cv::Ptr<cv::aruco::CharucoBoard>& board) {
  Views out;
  test::SimRig r({}, 1, 8, {}, {}, {}, cal);
  EXPECT_TRUE(r.ok()) << r.build_error;
  if (!r.ok()) return out;
  r.startAll(std::vector<Pattern>(kShots, Pattern::full()), shippedBoard());
  const cv::Ptr<cv::aruco::DetectorParameters> params = cv::aruco::DetectorParameters::create();
  for (int shot = 0; shot < kShots; ++shot) {
    const auto frames = r.shoot(Pattern::full(), Polarization::Cross);
    EXPECT_EQ(frames.size(), 1u);
    if (frames.empty()) return out;
    const cv::Mat raw(frames[0].height, frames[0].width, CV_16UC1, const_cast<std::uint8_t*>(frames[0].pixels.data()));
    cv::Mat img;
    raw.convertTo(img, CV_8U, 255.0 / 4095.0);
    if (std::getenv("POLARIG_BOARD_DUMP"))
      cv::imwrite(std::string(std::getenv("POLARIG_BOARD_DUMP")) + "/board_" + std::to_string(shot) + ".png", img);
    std::vector<std::vector<cv::Point2f>> marker_corners;
    std::vector<int> marker_ids;
    cv::aruco::detectMarkers(img, board->dictionary, marker_corners, marker_ids, params);
    std::vector<cv::Point2f> corners;
    std::vector<int> ids;
    if (!marker_ids.empty())
      cv::aruco::interpolateCornersCharuco(marker_corners, marker_ids, img, board, corners, ids);
    // OpenCV 4.6 stops refining at 0.1 px steps (cornerRefinementMinAccuracy)
    // from a start half a pixel off (contour marker corners), which leaves
    // every corner about +0.5 px in x and y; refining again converges.
    if (!corners.empty())
      cv::cornerSubPix(img, corners, cv::Size(5, 5), cv::Size(-1, -1),
                       cv::TermCriteria(cv::TermCriteria::EPS + cv::TermCriteria::COUNT, 100, 1e-4));
    out.counts.push_back(static_cast<int>(ids.size()));
    out.corners.push_back(corners);
    out.ids.push_back(ids);
  }
  std::printf("board prepare %.0f ms\n", r.counters(r.cam())["prepare_us_total"].get<double>() / 1000);
  const auto files = r.cam().takeAttachments();
  for (const auto& a : files)
    if (a.relative_path == "truth/cam0/board.json") out.board_truth = nlohmann::json::parse(a.bytes);
  return out;
}

TEST(SimBoard, EveryCameraFindsTheCornersAndOneCameraCalibratesToTheTruth) {
  const BoardSpec spec = shippedBoard();
  const cv::Ptr<cv::aruco::CharucoBoard> board = cv::aruco::CharucoBoard::create(
      spec.squares_x, spec.squares_y, static_cast<float>(spec.square_m), static_cast<float>(spec.marker_m),
      cv::aruco::getPredefinedDictionary(cv::aruco::DICT_5X5_100));
  const int all = (spec.squares_x - 1) * (spec.squares_y - 1);
  for (int cam = 0; cam < 2; ++cam) {
    const drivers::CameraCalibration cal = embeddedCamera(cam);
    const Views v = shootBoard(cal, board);
    ASSERT_EQ(v.counts.size(), static_cast<std::size_t>(kShots));
    std::string counts;
    for (int n : v.counts) counts += std::to_string(n) + " ";
    std::printf("cam%d corners per pose (of %d): %s\n", cam, all, counts.c_str());
    for (int shot = 0; shot < kShots; ++shot) EXPECT_GE(v.counts[static_cast<std::size_t>(shot)], all * 95 / 100) << "cam" << cam << " pose " << shot;

    // Truth: one pulse per shot, poses in order.
    ASSERT_EQ(v.board_truth.at("pulses").size(), static_cast<std::size_t>(kShots));
    for (int shot = 0; shot < kShots; ++shot)
      EXPECT_EQ(v.board_truth.at("pulses")[static_cast<std::size_t>(shot)].at("pose").get<int>(), shot);

    // The detected corners against the true corners projected with the true
    // calibration (OpenCV's projectPoints): the rendering's geometric error.
    {
      const auto poses = boardPoses(kShots);
      const Eigen::Matrix3d Rc = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(cal.rotation.data());
      const Eigen::Vector3d tc(cal.translation[0], cal.translation[1], cal.translation[2]);
      const cv::Matx33d K(cal.fx, 0, cal.cx, 0, cal.fy, cal.cy, 0, 0, 1);
      const std::vector<double> dist(cal.distortion.begin(), cal.distortion.end());
      double sum2 = 0, worst = 0;
      int n = 0;
      for (int shot = 0; shot < kShots; ++shot) {
        const BoardPose& p = poses[static_cast<std::size_t>(shot)];
        const Eigen::Matrix3d Rb = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(p.rotation.data());
        const Eigen::Vector3d tb(p.translation[0], p.translation[1], p.translation[2]);
        std::vector<cv::Point3d> cam_pts;
        for (int id : v.ids[static_cast<std::size_t>(shot)]) {
          const cv::Point3f o = board->chessboardCorners[static_cast<std::size_t>(id)];
          const Eigen::Vector3d xb(o.x - spec.squares_x * spec.square_m / 2, -(o.y - spec.squares_y * spec.square_m / 2), 0);
          const Eigen::Vector3d xc = Rc * (Rb * xb + tb) + tc;
          cam_pts.push_back({xc.x(), xc.y(), xc.z()});
        }
        std::vector<cv::Point2d> proj;
        const cv::Mat zero = cv::Mat::zeros(3, 1, CV_64F);
        cv::projectPoints(cam_pts, zero, zero, K, dist, proj);
        for (std::size_t i = 0; i < proj.size(); ++i) {
          const cv::Point2f d = v.corners[static_cast<std::size_t>(shot)][i];
          const double e = std::hypot(d.x - proj[i].x, d.y - proj[i].y);
          sum2 += e * e;
          worst = std::max(worst, e);
          ++n;
        }
      }
      const double rms = std::sqrt(sum2 / std::max(1, n));
      std::printf("cam%d detected vs true corners: rms %.3f px, max %.3f px over %d corners\n", cam, rms, worst, n);
      EXPECT_LT(rms, 0.15);
    }

    // Single-camera calibration, OpenCV's full model (k1 k2 p1 p2 k3).
    cv::Mat K = (cv::Mat_<double>(3, 3) << 2800, 0, 512, 0, 2800, 384, 0, 0, 1), dist;
    std::vector<cv::Mat> rvecs, tvecs;
    const double rms = cv::aruco::calibrateCameraCharuco(v.corners, v.ids, board, cv::Size(cal.width, cal.height), K,
                                                         dist, rvecs, tvecs, cv::CALIB_USE_INTRINSIC_GUESS);
    const double fx_err = K.at<double>(0, 0) / cal.fx - 1, fy_err = K.at<double>(1, 1) / cal.fy - 1;
    std::printf("cam%d calibrateCameraCharuco: rms %.3f px, fx %.2f (%+.3f %%), fy %.2f (%+.3f %%), cx %.2f, cy %.2f, "
                "k1 %.4f k2 %.4f p1 %.5f p2 %.5f k3 %.4f\n",
                cam, rms, K.at<double>(0, 0), 100 * fx_err, K.at<double>(1, 1), 100 * fy_err, K.at<double>(0, 2),
                K.at<double>(1, 2), dist.at<double>(0), dist.at<double>(1), dist.at<double>(2), dist.at<double>(3),
                dist.at<double>(4));
    EXPECT_LT(rms, 0.3);
    EXPECT_LT(std::abs(fx_err), 0.002);
    EXPECT_LT(std::abs(fy_err), 0.002);
    EXPECT_NEAR(K.at<double>(0, 2), cal.cx, 2.0);
    EXPECT_NEAR(K.at<double>(1, 2), cal.cy, 2.0);

    // The reference pose (shot 0) is the rig frame: with the true
    // intrinsics, the board's pose in the camera is the camera's extrinsics
    // composed with the board frame's relation to OpenCV 4.6's object points
    // (origin at the print's top-left corner, y down the print, z into it):
    // X_board = F (X_opencv - (W/2, H/2, 0)), F = diag(1, -1, -1).
    cv::Mat Kt = (cv::Mat_<double>(3, 3) << cal.fx, 0, cal.cx, 0, cal.fy, cal.cy, 0, 0, 1);
    std::vector<double> dt(cal.distortion.begin(), cal.distortion.end());
    cv::Vec3d rvec, tvec;
    ASSERT_TRUE(cv::aruco::estimatePoseCharucoBoard(v.corners[0], v.ids[0], board, Kt, dt, rvec, tvec));
    cv::Matx33d Rm;
    cv::Rodrigues(rvec, Rm);
    const Eigen::Matrix3d R = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(cal.rotation.data());
    const Eigen::Vector3d offset(spec.squares_x * spec.square_m / 2, spec.squares_y * spec.square_m / 2, 0);
    const Eigen::Matrix3d F = Eigen::Vector3d(1, -1, -1).asDiagonal();
    const Eigen::Matrix3d R_true = R * F;
    const Eigen::Vector3d t_true =
        Eigen::Vector3d(cal.translation[0], cal.translation[1], cal.translation[2]) - R_true * offset;
    Eigen::Matrix3d Re;
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) Re(a, b) = Rm(a, b);
    const double angle = Eigen::AngleAxisd(Re * R_true.transpose()).angle() * 180 / M_PI;
    const double dt_mm = (Eigen::Vector3d(tvec[0], tvec[1], tvec[2]) - t_true).norm() * 1e3;
    std::printf("cam%d reference pose vs truth: %.4f deg, %.3f mm\n", cam, angle, dt_mm);
    EXPECT_LT(angle, 0.1);
    EXPECT_LT(dt_mm, 1.0);
  }
}

TEST(SimBoard, PosesKeepTheBoardInBothEmbeddedCameras) {
  const auto poses = boardPoses(kShots);
  ASSERT_EQ(poses.size(), static_cast<std::size_t>(kShots));
  EXPECT_EQ(poses[0].rotation, (std::array<double, 9>{1, 0, 0, 0, 1, 0, 0, 0, 1}));
  EXPECT_EQ(poses[0].translation, (Vec3{0, 0, 0}));
  auto model = BoardModel::make(shippedBoard());
  ASSERT_TRUE(model.ok()) << model.error().message;
  EXPECT_NEAR(model->widthM(), 12 * 0.018, 1e-12);  // 11 squares and two half-square margins
  double a = 0;
  EXPECT_FALSE(model->albedo(0.2, 0, a));
  // The top-left square of the print is black (OpenCV's layout).
  ASSERT_TRUE(model->albedo(-5 * 0.018, 4 * 0.018, a));
  EXPECT_EQ(a, BoardModel::kBlack);
  BoardSpec bad = shippedBoard();
  bad.dictionary = "DICT_9X9_1";
  EXPECT_FALSE(BoardModel::make(bad).ok());
}

}  // namespace
}  // namespace polarig::sim
