#include "polarig/sim/board.h"

#include <algorithm>
#include <cmath>
#include <map>
#include <thread>

#include <Eigen/Dense>
#include <opencv2/aruco/charuco.hpp>

#include "polarig/sim/lens.h"

namespace polarig::sim {
namespace {

using Eigen::Matrix3d;
using Eigen::Vector3d;

constexpr int kTexelsPerSquare = 100;  // chessboard edges fall on texel edges
constexpr int kMarginTexels = kTexelsPerSquare / 2;

// (rx, ry, rz) degrees, R = Rz Ry Rx; (tx, ty, tz) millimetres. Chosen for
// what a calibration needs to see over the embedded rig's narrow field
// (+-10 x +-7.5 degrees at 1 m): tilts of 35-45 degrees about x, about y and
// about both (the perspective foreshortening that pins the principal point
// and the focal length; 30 degrees was too little: 1.3-3.4 px), boards
// pushed into the frame's corners and edges (partly outside it: the
// distortion needs corners at the frame's rim), and distances from 150 mm
// farther to 250 mm nearer than the rig origin. Every tilt keeps the printed
// face within about 55 degrees of both cameras' view, where the markers are
// still found. The shipped protocol uses the first 20 (30 shots drop frames
// on the loaded embedded rig); poses 20-29 are for longer protocols.
constexpr double kPoses[][6] = {
    {0, 0, 0, 0, 0, 0},            {40, 0, 0, 0, 0, 0},           {-40, 0, 0, 0, 0, 0},
    {0, 40, 0, 0, 0, 0},           {0, -40, 0, 0, 0, 0},          {30, 30, 10, -60, 40, 50},
    {-30, 30, -10, 60, -40, 50},   {30, -30, 15, 60, 40, -50},    {-30, -30, -15, -60, -40, -50},
    {0, 0, 30, 0, 0, 200},         {15, -15, 0, 0, 0, 250},       {-15, 15, -20, 0, 0, -150},
    {25, -25, 5, -95, -70, 30},    {-25, -25, -5, 95, -70, 30},   {25, 25, -5, -95, 70, 30},
    {-25, 25, 5, 95, 70, 30},      {0, 0, -10, -120, 0, 80},      {0, 0, 10, 120, 0, 80},
    {20, 0, 0, 0, 110, 40},        {-20, 0, 0, 0, -110, 40},      {45, 10, 0, 0, 30, -80},
    {-45, -10, 0, 0, -30, -80},    {10, 45, 20, 30, 0, 100},      {-10, -45, -20, -30, 0, 100},
    {35, -20, -25, -40, 60, 150},  {-35, 20, 25, 40, -60, 150},   {30, 35, 0, 70, 70, -120},
    {-30, -35, 0, -70, -70, -120}, {-20, 35, -15, -80, 50, 200},  {20, -35, 15, 80, -50, 200},
};

const std::map<std::string, int>& dictionaries() {
  static const std::map<std::string, int> d = {
      {"DICT_4X4_50", cv::aruco::DICT_4X4_50},       {"DICT_4X4_100", cv::aruco::DICT_4X4_100},
      {"DICT_4X4_250", cv::aruco::DICT_4X4_250},     {"DICT_4X4_1000", cv::aruco::DICT_4X4_1000},
      {"DICT_5X5_50", cv::aruco::DICT_5X5_50},       {"DICT_5X5_100", cv::aruco::DICT_5X5_100},
      {"DICT_5X5_250", cv::aruco::DICT_5X5_250},     {"DICT_5X5_1000", cv::aruco::DICT_5X5_1000},
      {"DICT_6X6_50", cv::aruco::DICT_6X6_50},       {"DICT_6X6_100", cv::aruco::DICT_6X6_100},
      {"DICT_6X6_250", cv::aruco::DICT_6X6_250},     {"DICT_6X6_1000", cv::aruco::DICT_6X6_1000},
      {"DICT_7X7_50", cv::aruco::DICT_7X7_50},       {"DICT_7X7_100", cv::aruco::DICT_7X7_100},
      {"DICT_7X7_250", cv::aruco::DICT_7X7_250},     {"DICT_7X7_1000", cv::aruco::DICT_7X7_1000},
      {"DICT_ARUCO_ORIGINAL", cv::aruco::DICT_ARUCO_ORIGINAL},
      {"DICT_APRILTAG_16h5", cv::aruco::DICT_APRILTAG_16h5},
      {"DICT_APRILTAG_25h9", cv::aruco::DICT_APRILTAG_25h9},
      {"DICT_APRILTAG_36h10", cv::aruco::DICT_APRILTAG_36h10},
      {"DICT_APRILTAG_36h11", cv::aruco::DICT_APRILTAG_36h11}};
  return d;
}

// Runs work(b) for b in [0, bands), band 0 on the calling thread.
template <typename Work>
void parallelBands(int bands, const Work& work) {
  std::vector<std::thread> workers;
  for (int b = 1; b < bands; ++b) workers.emplace_back([&work, b] { work(b); });
  work(0);
  for (auto& t : workers) t.join();
}

}  // namespace

std::vector<BoardPose> boardPoses(int count) {
  std::vector<BoardPose> out;
  constexpr int n = static_cast<int>(sizeof kPoses / sizeof kPoses[0]);
  for (int i = 0; i < count; ++i) {
    const double* p = kPoses[i % n];
    const double d = M_PI / 180.0;
    const Matrix3d R = (Eigen::AngleAxisd(p[2] * d, Vector3d::UnitZ()) *
                        Eigen::AngleAxisd(p[1] * d, Vector3d::UnitY()) *
                        Eigen::AngleAxisd(p[0] * d, Vector3d::UnitX()))
                           .toRotationMatrix();
    BoardPose pose;
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) pose.rotation[static_cast<std::size_t>(r * 3 + c)] = R(r, c);
    pose.translation = {p[3] * 1e-3, p[4] * 1e-3, p[5] * 1e-3};
    out.push_back(pose);
  }
  return out;
}

Result<BoardModel> BoardModel::make(const BoardSpec& spec) {
  const auto it = dictionaries().find(spec.dictionary);
  if (spec.type != "charuco" || it == dictionaries().end())
    return makeError(ErrorCode::InvalidParams, "bad_board",
                     "board: not a ChArUco board with an OpenCV dictionary (" + spec.type + ", " +
                         spec.dictionary + ")");
  if (spec.squares_x < 3 || spec.squares_y < 3 || !(spec.marker_m > 0 && spec.marker_m < spec.square_m))
    return makeError(ErrorCode::InvalidParams, "bad_board", "board: sizes out of range");
  BoardModel m;
  m.spec_ = spec;
  m.texel_m_ = spec.square_m / kTexelsPerSquare;
  m.cols_ = spec.squares_x * kTexelsPerSquare + 2 * kMarginTexels;
  m.rows_ = spec.squares_y * kTexelsPerSquare + 2 * kMarginTexels;
  cv::Mat img;
  try {
    const cv::Ptr<cv::aruco::Dictionary> dict = cv::aruco::getPredefinedDictionary(it->second);
    const cv::Ptr<cv::aruco::CharucoBoard> board = cv::aruco::CharucoBoard::create(
        spec.squares_x, spec.squares_y, static_cast<float>(spec.square_m), static_cast<float>(spec.marker_m),
        dict);
    board->draw(cv::Size(m.cols_, m.rows_), img, kMarginTexels, 1);
  } catch (const cv::Exception& e) {
    return makeError(ErrorCode::InvalidParams, "bad_board", std::string("board: OpenCV cannot draw it: ") + e.what());
  }
  if (img.cols != m.cols_ || img.rows != m.rows_ || img.type() != CV_8UC1)
    return makeError(ErrorCode::Internal, "bad_board", "board: OpenCV drew an image of an unexpected size");
  m.white_.resize(static_cast<std::size_t>(m.cols_) * m.rows_);
  for (int r = 0; r < m.rows_; ++r)
    for (int c = 0; c < m.cols_; ++c)
      m.white_[static_cast<std::size_t>(r) * m.cols_ + c] = img.at<std::uint8_t>(r, c) >= 128 ? 1 : 0;
  return m;
}

double BoardModel::widthM() const { return cols_ * texel_m_; }
double BoardModel::heightM() const { return rows_ * texel_m_; }

bool BoardModel::albedo(double x, double y, double& out) const {
  // Texel (c, r) covers x in [c - cols/2, c + 1 - cols/2) texels, y down from the top.
  const double fc = std::floor(x / texel_m_ + cols_ / 2.0), fr = std::floor(rows_ / 2.0 - y / texel_m_);
  if (fc < 0 || fr < 0 || fc >= cols_ || fr >= rows_) return false;
  out = white_[static_cast<std::size_t>(fr) * cols_ + static_cast<std::size_t>(fc)] ? kWhite : kBlack;
  return true;
}

PixelCorners PixelCorners::build(const drivers::CameraCalibration& cal) {
  PixelCorners g;
  g.width = cal.width;
  g.height = cal.height;
  const std::size_t gw = static_cast<std::size_t>(cal.width) + 1;
  const std::size_t n = gw * (static_cast<std::size_t>(cal.height) + 1);
  g.x.resize(n);
  g.y.resize(n);
  g.ok.assign(n, 0);
  const LensModel lens{cal.distortion};
  const int bands = std::clamp(static_cast<int>(std::thread::hardware_concurrency()), 1, 16);
  parallelBands(bands, [&](int b) {
    for (int j = b; j <= cal.height; j += bands)
      for (int i = 0; i <= cal.width; ++i) {
        const std::size_t k = static_cast<std::size_t>(j) * gw + static_cast<std::size_t>(i);
        // Pixel centres are integers (OpenCV), so pixel x spans [x - 0.5, x + 0.5].
        g.ok[k] = lens.undistort((i - 0.5 - cal.cx) / cal.fx, (j - 0.5 - cal.cy) / cal.fy, g.x[k], g.y[k]) ? 1 : 0;
      }
  });
  return g;
}

std::vector<float> renderBoard(const BoardModel& board, const BoardPose& pose,
                               const drivers::CameraCalibration& cal, const PixelCorners& g, int supersample) {
  const int W = cal.width, H = cal.height;
  std::vector<float> out(static_cast<std::size_t>(W) * H, 0.0f);
  if (g.width != W || g.height != H) return out;
  const Matrix3d Rc = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(cal.rotation.data());
  const Matrix3d Rb = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(pose.rotation.data());
  const Vector3d tc(cal.translation[0], cal.translation[1], cal.translation[2]);
  const Vector3d tb(pose.translation[0], pose.translation[1], pose.translation[2]);
  // The camera sees the printed face only from its front side.
  const Vector3d centre = -Rc.transpose() * tc;
  if (Rb.col(2).dot(centre - tb) <= 0) return out;
  // Board plane to normalised image: x ~ M (u, v, 1); its inverse maps back.
  Matrix3d M;
  M.col(0) = Rc * Rb.col(0);
  M.col(1) = Rc * Rb.col(1);
  M.col(2) = Rc * tb + tc;
  const Matrix3d Hinv = M.inverse();
  const int ss = std::max(1, supersample);
  const std::size_t gw = static_cast<std::size_t>(W) + 1;
  auto sampleAt = [&](double x, double y) {
    const Vector3d q = Hinv * Vector3d(x, y, 1.0);
    double a = 0;
    if (q.z() <= 0 || !board.albedo(q.x() / q.z(), q.y() / q.z(), a)) return 0.0;  // behind, or off the board
    return a;
  };
  // What each pixel corner sees, once per pose (shared by four pixels).
  std::vector<float> node(g.x.size(), -1.0f);
  const int bands = std::clamp(static_cast<int>(std::thread::hardware_concurrency()), 1, 16);
  parallelBands(bands, [&](int b) {
    for (int j = b; j <= H; j += bands)
      for (int i = 0; i <= W; ++i) {
        const std::size_t k = static_cast<std::size_t>(j) * gw + static_cast<std::size_t>(i);
        if (g.ok[k]) node[k] = static_cast<float>(sampleAt(g.x[k], g.y[k]));
      }
  });
  parallelBands(bands, [&](int b) {
    for (int y = b; y < H; y += bands)
      for (int x = 0; x < W; ++x) {
        const std::size_t k00 = static_cast<std::size_t>(y) * gw + static_cast<std::size_t>(x);
        const std::size_t k10 = k00 + 1, k01 = k00 + gw, k11 = k01 + 1;
        if (node[k00] < 0 || node[k10] < 0 || node[k01] < 0 || node[k11] < 0) continue;
        auto at = [&](double s, double t) {  // s, t in [0, 1] across the pixel
          const double px = (1 - t) * ((1 - s) * g.x[k00] + s * g.x[k10]) + t * ((1 - s) * g.x[k01] + s * g.x[k11]);
          const double py = (1 - t) * ((1 - s) * g.y[k00] + s * g.y[k10]) + t * ((1 - s) * g.y[k01] + s * g.y[k11]);
          return sampleAt(px, py);
        };
        const double c = at(0.5, 0.5);
        const bool uniform = node[k00] == static_cast<float>(c) && node[k10] == node[k00] &&
                             node[k01] == node[k00] && node[k11] == node[k00];
        if (uniform || ss == 1) {
          out[static_cast<std::size_t>(y) * W + x] = static_cast<float>(c);
          continue;
        }
        double sum = 0;
        for (int j = 0; j < ss; ++j)
          for (int i = 0; i < ss; ++i) sum += at((i + 0.5) / ss, (j + 0.5) / ss);
        out[static_cast<std::size_t>(y) * W + x] = static_cast<float>(sum / (ss * ss));
      }
  });
  return out;
}

}  // namespace polarig::sim
