// The simulated ChArUco board, checked with OpenCV's own detector and
// calibration: every camera of the embedded rig finds the corners at every
// pose of the shipped charuco-calibration protocol, and a single-camera
// calibrateCameraCharuco on one camera's frames gives back its true focal
// length within 0.2 % (geometric exactness of board, lens and renderer).
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <cstdio>
#include <random>
#include <opencv2/aruco/charuco.hpp>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "polarig/geometry/calibration.h"
#include "polarig/sim/board.h"
#include "sim_rig.h"
#include "truth.h"

namespace polarig::sim {
namespace {

// config/protocols/charuco-calibration.json's board and shot count.
BoardSpec shippedBoard() {
  BoardSpec b;
  b.squares_x = 17;
  b.squares_y = 13;
  b.square_m = 0.012;
  b.marker_m = 0.0072;
  b.dictionary = "DICT_5X5_250";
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

// Every chessboard corner of `spec` (charuco id order) projected through
// camera `cal` (its lens included) at `pose`; empty when the camera sees the
// back of the board.
std::vector<cv::Point2d> projectCorners(const BoardSpec& spec, const drivers::CameraCalibration& cal,
                                        const BoardPose& pose) {
  const Eigen::Matrix3d Rc = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(cal.rotation.data());
  const Eigen::Vector3d tc(cal.translation[0], cal.translation[1], cal.translation[2]);
  const Eigen::Matrix3d Rb = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(pose.rotation.data());
  const Eigen::Vector3d tb(pose.translation[0], pose.translation[1], pose.translation[2]);
  if (Rb.col(2).dot(-Rc.transpose() * tc - tb) <= 0) return {};
  std::vector<cv::Point3d> pts;
  for (int y = 0; y < spec.squares_y - 1; ++y)
    for (int x = 0; x < spec.squares_x - 1; ++x) {
      // OpenCV's corner (x + 1, y + 1) squares from the print's top-left, in the board frame.
      const Eigen::Vector3d xb((x + 1 - spec.squares_x / 2.0) * spec.square_m,
                               -(y + 1 - spec.squares_y / 2.0) * spec.square_m, 0);
      const Eigen::Vector3d xc = Rc * (Rb * xb + tb) + tc;
      pts.push_back({xc.x(), xc.y(), xc.z()});
    }
  const cv::Matx33d K(cal.fx, 0, cal.cx, 0, cal.fy, cal.cy, 0, 0, 1);
  const std::vector<double> dist(cal.distortion.begin(), cal.distortion.end());
  std::vector<cv::Point2d> uv;
  const cv::Mat zero = cv::Mat::zeros(3, 1, CV_64F);
  cv::projectPoints(pts, zero, zero, K, dist, uv);
  return uv;
}

bool insideFrame(const cv::Point2d& p, const drivers::CameraCalibration& cal, double margin) {
  return p.x >= margin && p.y >= margin && p.x <= cal.width - 1 - margin && p.y <= cal.height - 1 - margin;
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
      cv::aruco::getPredefinedDictionary(cv::aruco::DICT_5X5_250));
  const int all = (spec.squares_x - 1) * (spec.squares_y - 1);
  for (int cam = 0; cam < 2; ++cam) {
    const drivers::CameraCalibration cal = embeddedCamera(cam);
    const Views v = shootBoard(cal, board);
    ASSERT_EQ(v.counts.size(), static_cast<std::size_t>(kShots));
    std::string counts;
    for (int n : v.counts) counts += std::to_string(n) + " ";
    std::printf("cam%d corners per pose (of %d): %s\n", cam, all, counts.c_str());
    // Poses push the board partly out of the frame: 75 % of the corners
    // projected at least 10 px inside it are found (and 8 at the least,
    // where the camera sees the board at all). Measured: 76-100 %, the
    // least at 40-45 degree tilts, where the 7.2 mm markers are 2 px a bit.
    const auto poses = boardPoses(kShots);
    for (int shot = 0; shot < kShots; ++shot) {
      int inside = 0;
      for (const cv::Point2d& p : projectCorners(spec, cal, poses[static_cast<std::size_t>(shot)]))
        inside += insideFrame(p, cal, 10) ? 1 : 0;
      EXPECT_GE(v.counts[static_cast<std::size_t>(shot)], inside * 75 / 100) << "cam" << cam << " pose " << shot;
      std::printf("%d/%d ", v.counts[static_cast<std::size_t>(shot)], inside);
      if (inside >= 16) {
        EXPECT_GE(v.counts[static_cast<std::size_t>(shot)], 8) << "cam" << cam << " pose " << shot;
      }
    }

    // Truth: one pulse per shot, poses in order.
    ASSERT_EQ(v.board_truth.at("pulses").size(), static_cast<std::size_t>(kShots));
    for (int shot = 0; shot < kShots; ++shot)
      EXPECT_EQ(v.board_truth.at("pulses")[static_cast<std::size_t>(shot)].at("pose").get<int>(), shot);

    // The detected corners against the true corners projected with the true
    // calibration (OpenCV's projectPoints): the rendering's geometric error.
    {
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

    // Single-camera calibration, OpenCV's model without k3 (the field is
    // too narrow to show r^6: a free k3 trades with the principal point, as
    // `polarig calibrate` knows too).
    cv::Mat K = (cv::Mat_<double>(3, 3) << 2800, 0, 512, 0, 2800, 384, 0, 0, 1), dist;
    std::vector<cv::Mat> rvecs, tvecs;
    const double rms = cv::aruco::calibrateCameraCharuco(v.corners, v.ids, board, cv::Size(cal.width, cal.height), K,
                                                         dist, rvecs, tvecs,
                                                         cv::CALIB_USE_INTRINSIC_GUESS | cv::CALIB_FIX_K3);
    const double fx_err = K.at<double>(0, 0) / cal.fx - 1, fy_err = K.at<double>(1, 1) / cal.fy - 1;
    std::printf("cam%d calibrateCameraCharuco: rms %.3f px, fx %.2f (%+.3f %%), fy %.2f (%+.3f %%), cx %.2f, cy %.2f, "
                "k1 %.4f k2 %.4f p1 %.5f p2 %.5f k3 %.4f\n",
                cam, rms, K.at<double>(0, 0), 100 * fx_err, K.at<double>(1, 1), 100 * fy_err, K.at<double>(0, 2),
                K.at<double>(1, 2), dist.at<double>(0), dist.at<double>(1), dist.at<double>(2), dist.at<double>(3),
                dist.at<double>(4));
    EXPECT_LT(rms, 0.3);
    EXPECT_LT(std::abs(fx_err), 0.002);
    EXPECT_LT(std::abs(fy_err), 0.002);
    // One camera alone is noise-limited over this field (2.2 px measured;
    // the joint solve of both is the figure that counts).
    EXPECT_NEAR(K.at<double>(0, 2), cal.cx, 3.0);
    EXPECT_NEAR(K.at<double>(1, 2), cal.cy, 3.0);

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
  EXPECT_NEAR(model->widthM(), 18 * 0.012, 1e-12);  // 17 squares and two half-square margins
  double a = 0;
  EXPECT_FALSE(model->albedo(0.2, 0, a));
  // The top-left square of the print is black (OpenCV's layout).
  ASSERT_TRUE(model->albedo(-8 * 0.012, 6 * 0.012, a));
  EXPECT_EQ(a, BoardModel::kBlack);
  BoardSpec bad = shippedBoard();
  bad.dictionary = "DICT_9X9_1";
  EXPECT_FALSE(BoardModel::make(bad).ok());
}

// What the pose list lets a calibration recover, without rendering: the
// board's corners projected through the embedded rig's true cameras (lens
// included) at every pose, kept where at least 10 px inside the frame and on
// the printed side, plus 0.07 px of Gaussian noise per axis (the detector's
// measured error on the rendered board: 0.10 px RMS), solved by the same joint
// refinement as `polarig calibrate`, over 3 noise seeds (about 6 s quiet).
TEST(SimBoard, PoseListConstrainsTheRigCalibration) {
  const BoardSpec spec = shippedBoard();
  geometry::BoardSpec gb{spec.squares_x, spec.squares_y, spec.square_m, spec.marker_m, spec.dictionary};
  const auto poses = boardPoses(kShots);
  double worst_pp = 0, worst_deg = 0, worst_mm = 0, worst_f = 0, pp2 = 0, deg2 = 0;
  for (unsigned seed = 1; seed <= 3; ++seed) {
    std::mt19937 rng(seed);
    std::normal_distribution<double> noise(0, 0.07);
    std::vector<geometry::CameraViews> views;
    for (int cam = 0; cam < 2; ++cam) {
      const drivers::CameraCalibration cal = embeddedCamera(cam);
      geometry::CameraViews cv_{"cam" + std::to_string(cam), cal.width, cal.height, {}};
      for (int shot = 0; shot < kShots; ++shot) {
        const std::vector<cv::Point2d> uv = projectCorners(spec, cal, poses[static_cast<std::size_t>(shot)]);
        geometry::BoardView v;
        v.shot = shot;
        for (std::size_t k = 0; k < uv.size(); ++k) {
          if (!insideFrame(uv[k], cal, 10)) continue;
          v.corners.emplace_back(static_cast<float>(uv[k].x + noise(rng)), static_cast<float>(uv[k].y + noise(rng)));
          v.ids.push_back(static_cast<int>(k));
        }
        if (v.ids.size() >= 8) cv_.views.push_back(v);
      }
      views.push_back(cv_);
    }
    auto sol = geometry::solveRig(gb, views, geometry::SolveOptions{});
    ASSERT_TRUE(sol.ok()) << sol.error().message;
    for (int cam = 0; cam < 2; ++cam) {
      const drivers::CameraCalibration cal = embeddedCamera(cam);
      const geometry::CameraModel& m = sol->cameras[static_cast<std::size_t>(cam)].model;
      cv::Matx33d Rt;
      for (int i = 0; i < 9; ++i) Rt.val[i] = cal.rotation[static_cast<std::size_t>(i)];
      const cv::Vec3d t_true(cal.translation[0], cal.translation[1], cal.translation[2]);
      const cv::Matx33d d = m.R * Rt.t();
      const double deg = std::acos(std::clamp((cv::trace(d) - 1) / 2, -1.0, 1.0)) * 180 / M_PI;
      const double pp = std::hypot(m.cx - cal.cx, m.cy - cal.cy);
      const double mm = 1e3 * cv::norm(m.centre() - (-(Rt.t() * t_true)));
      const double f = 100 * std::abs(m.fx / cal.fx - 1);
      std::printf("seed %u cam%d: principal point %.2f px, orientation %.4f deg, centre %.3f mm, focal %.4f %%, "
                  "k1 %.4f k2 %.4f k3 %.4f, rms %.3f px\n",
                  seed, cam, pp, deg, mm, f, m.distortion[0], m.distortion[1], m.distortion[4],
                  sol->cameras[static_cast<std::size_t>(cam)].rms_px);
      worst_pp = std::max(worst_pp, pp), worst_deg = std::max(worst_deg, deg);
      pp2 += pp * pp / 6, deg2 += deg * deg / 6;
      worst_mm = std::max(worst_mm, mm), worst_f = std::max(worst_f, f);
    }
  }
  std::printf("over 3 seeds x 2 cameras: principal point RMS %.2f px, worst %.2f px; orientation RMS %.4f deg, "
              "worst %.4f deg; worst centre %.3f mm, worst focal %.4f %%\n",
              std::sqrt(pp2), worst_pp, std::sqrt(deg2), worst_deg, worst_mm, worst_f);
  // Noise-limited over this +-10 degree field: with the shipped 20 shots,
  // RMS 1.3 px and 0.029 deg (worst 2.6 px, 0.057 deg); 30 shots gave
  // 0.72 px (docs/reconstruction.md "Calibration"). Guards beyond those:
  EXPECT_LT(std::sqrt(pp2), 1.8);
  EXPECT_LT(std::sqrt(deg2), 0.04);
  EXPECT_LT(worst_pp, 3.5);
  EXPECT_LT(worst_deg, 0.08);
  EXPECT_LT(worst_mm, 0.5);
  EXPECT_LT(worst_f, 0.1);
}

}  // namespace
}  // namespace polarig::sim
