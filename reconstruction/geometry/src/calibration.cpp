// ChArUco rig calibration: detection, per-camera intrinsics, one joint
// Levenberg-Marquardt refinement over all views.
#include "polarig/geometry/calibration.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <ctime>
#include <map>
#include <set>
#include <thread>

#include <Eigen/Dense>
#include <opencv2/aruco/charuco.hpp>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "polarig/common/files.h"

namespace polarig::geometry {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

const std::pair<const char*, cv::aruco::PREDEFINED_DICTIONARY_NAME> kDictionaries[] = {
    {"DICT_4X4_50", cv::aruco::DICT_4X4_50},         {"DICT_4X4_100", cv::aruco::DICT_4X4_100},
    {"DICT_4X4_250", cv::aruco::DICT_4X4_250},       {"DICT_4X4_1000", cv::aruco::DICT_4X4_1000},
    {"DICT_5X5_50", cv::aruco::DICT_5X5_50},         {"DICT_5X5_100", cv::aruco::DICT_5X5_100},
    {"DICT_5X5_250", cv::aruco::DICT_5X5_250},       {"DICT_5X5_1000", cv::aruco::DICT_5X5_1000},
    {"DICT_6X6_50", cv::aruco::DICT_6X6_50},         {"DICT_6X6_100", cv::aruco::DICT_6X6_100},
    {"DICT_6X6_250", cv::aruco::DICT_6X6_250},       {"DICT_6X6_1000", cv::aruco::DICT_6X6_1000},
    {"DICT_7X7_50", cv::aruco::DICT_7X7_50},         {"DICT_7X7_100", cv::aruco::DICT_7X7_100},
    {"DICT_7X7_250", cv::aruco::DICT_7X7_250},       {"DICT_7X7_1000", cv::aruco::DICT_7X7_1000},
    {"DICT_ARUCO_ORIGINAL", cv::aruco::DICT_ARUCO_ORIGINAL}, {"DICT_APRILTAG_16h5", cv::aruco::DICT_APRILTAG_16h5},
    {"DICT_APRILTAG_25h9", cv::aruco::DICT_APRILTAG_25h9},   {"DICT_APRILTAG_36h10", cv::aruco::DICT_APRILTAG_36h10},
    {"DICT_APRILTAG_36h11", cv::aruco::DICT_APRILTAG_36h11}};

Error boardError(const std::string& msg) { return paramError("board", "bad_board", msg); }

cv::Ptr<cv::aruco::CharucoBoard> makeBoard(const BoardSpec& b) {
  for (const auto& [name, id] : kDictionaries)
    if (b.dictionary == name)
      return cv::aruco::CharucoBoard::create(b.squares_x, b.squares_y, static_cast<float>(b.square_m),
                                             static_cast<float>(b.marker_m), cv::aruco::getPredefinedDictionary(id));
  return {};
}

// Rotation vector + translation <-> 4x4.
cv::Matx44d toMatrix(const cv::Vec3d& r, const cv::Vec3d& t) {
  cv::Matx33d R;
  cv::Rodrigues(r, R);
  cv::Matx44d m = cv::Matx44d::eye();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) m(i, j) = R(i, j);
    m(i, 3) = t[i];
  }
  return m;
}
void fromMatrix(const cv::Matx44d& m, cv::Vec3d& r, cv::Vec3d& t) {
  cv::Matx33d R;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) R(i, j) = m(i, j);
    t[i] = m(i, 3);
  }
  cv::Rodrigues(R, r);
}
cv::Matx44d inverse(const cv::Matx44d& m) {
  cv::Matx44d out = cv::Matx44d::eye();
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) out(i, j) = m(j, i);
  for (int i = 0; i < 3; ++i) out(i, 3) = -(out(i, 0) * m(0, 3) + out(i, 1) * m(1, 3) + out(i, 2) * m(2, 3));
  return out;
}

// The rig frame from the reference board pose (SESSION_FORMAT.md): origin at
// the board's centre, +x along squares_x, +z the face normal toward the
// cameras (OpenCV's board z points into the board), +y = z x x (OpenCV's
// board y points down the printed board, so +y is up when it is upright).
cv::Matx44d referenceBoardToRig(const BoardSpec& b) {
  const double cx = b.squares_x * b.square_m / 2, cy = b.squares_y * b.square_m / 2;
  return cv::Matx44d(1, 0, 0, -cx,  //
                     0, -1, 0, cy,   //
                     0, 0, -1, 0,    //
                     0, 0, 0, 1);
}

std::string isoNow() {
  const std::time_t t = std::time(nullptr);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buf;
}

std::uint64_t fnv1a(const std::string& s) {
  std::uint64_t h = 1469598103934665603ull;
  for (unsigned char ch : s) {
    h ^= ch;
    h *= 1099511628211ull;
  }
  return h;
}

std::string shotList(const std::vector<int>& shots) {
  std::string s;
  for (int v : shots) s += (s.empty() ? "" : ", ") + std::to_string(v);
  return s.empty() ? "none" : s;
}

// Parameter block of one camera in the joint refinement:
// rig->camera rotation vector (3), translation (3), fx fy cx cy (4), k1 k2 p1 p2 k3 (5).
constexpr int kCamParams = 15;
constexpr int kBoardParams = 6;  // board->rig rotation vector, translation

}  // namespace

Result<BoardSpec> boardFromJson(const json& j, const std::string& where) {
  if (!j.is_object()) return boardError(where + " is not an object");
  if (j.contains("type") && j.at("type") != "charuco")
    return boardError(where + ".type is " + j.at("type").dump() + ", only \"charuco\" is supported");
  BoardSpec b;
  for (auto [key, out] : {std::pair{"squares_x", &b.squares_x}, {"squares_y", &b.squares_y}}) {
    if (!j.contains(key) || !j.at(key).is_number_integer()) return boardError(where + "." + key + " is missing");
    *out = j.at(key).get<int>();
  }
  for (auto [key, out] : {std::pair{"square_m", &b.square_m}, {"marker_m", &b.marker_m}}) {
    if (!j.contains(key) || !j.at(key).is_number()) return boardError(where + "." + key + " is missing");
    *out = j.at(key).get<double>();
  }
  if (!j.contains("dictionary") || !j.at("dictionary").is_string()) return boardError(where + ".dictionary is missing");
  b.dictionary = j.at("dictionary").get<std::string>();
  if (b.squares_x < 3 || b.squares_y < 3) return boardError(where + ": a board needs at least 3x3 squares");
  if (!(b.square_m > 0) || !(b.marker_m > 0) || b.marker_m >= b.square_m)
    return boardError(where + ": need 0 < marker_m < square_m");
  if (!makeBoard(b)) return boardError(where + ".dictionary \"" + b.dictionary + "\" is not an OpenCV dictionary");
  const int markers = (b.squares_x * b.squares_y) / 2;
  const auto dict = makeBoard(b)->dictionary;
  if (dict->bytesList.rows < markers)
    return boardError(where + ": " + b.dictionary + " has " + std::to_string(dict->bytesList.rows) +
                      " markers, the board needs " + std::to_string(markers));
  return b;
}

Result<BoardSpec> parseBoardSpec(const std::string& text) {
  if (!text.empty() && text.front() == '{') {
    const json j = json::parse(text, nullptr, false);
    if (j.is_discarded()) return boardError("--board: not valid JSON");
    return boardFromJson(j, "--board");
  }
  int sx = 0, sy = 0;
  double sq = 0, mk = 0;
  char dict[64] = {0};
  if (std::sscanf(text.c_str(), "%dx%d:%lf:%lf:%63s", &sx, &sy, &sq, &mk, dict) != 5)
    return boardError("--board \"" + text + "\": expected SXxSY:SQUARE_M:MARKER_M:DICT (e.g. 7x5:0.04:0.03:DICT_5X5_100) or JSON");
  return boardFromJson({{"type", "charuco"}, {"squares_x", sx}, {"squares_y", sy}, {"square_m", sq}, {"marker_m", mk},
                        {"dictionary", dict}},
                       "--board");
}

json boardToJson(const BoardSpec& b) {
  return {{"type", "charuco"},      {"squares_x", b.squares_x}, {"squares_y", b.squares_y},
          {"square_m", b.square_m}, {"marker_m", b.marker_m},   {"dictionary", b.dictionary}};
}

std::vector<cv::Point3d> boardCorners(const BoardSpec& b) {
  std::vector<cv::Point3d> out;
  for (int y = 0; y < b.squares_y - 1; ++y)
    for (int x = 0; x < b.squares_x - 1; ++x) out.emplace_back((x + 1) * b.square_m, (y + 1) * b.square_m, 0.0);
  return out;
}

Result<BoardView> detectBoard(const cv::Mat& image, const BoardSpec& spec, int bit_depth) {
  const auto board = makeBoard(spec);
  if (!board) return boardError("unknown dictionary " + spec.dictionary);
  cv::Mat gray;
  if (image.depth() == CV_16U) {
    // Scale so the brightest 0.1 % sits near white: boards are rarely lit to
    // full scale, and the detector thresholds 8-bit images.
    std::vector<std::uint16_t> v;
    for (int y = 0; y < image.rows; y += 4)
      for (int x = 0; x < image.cols; x += 4) v.push_back(image.at<std::uint16_t>(y, x));
    double top = (1 << std::clamp(bit_depth, 1, 16)) - 1;
    if (!v.empty()) {
      auto it = v.begin() + static_cast<std::ptrdiff_t>(v.size() * 999 / 1000);
      std::nth_element(v.begin(), it, v.end());
      top = std::max(1.0, static_cast<double>(*it));
    }
    image.convertTo(gray, CV_8U, 240.0 / top);
  } else if (image.depth() == CV_8U) {
    gray = image;
  } else {
    return makeError(ErrorCode::InvalidParams, "bad_image", "not an 8- or 16-bit image");
  }
  if (gray.channels() != 1) cv::cvtColor(gray, gray, cv::COLOR_BGR2GRAY);
  BoardView view;
  try {
    std::vector<std::vector<cv::Point2f>> marker_corners, rejected;
    std::vector<int> marker_ids;
    auto params = cv::aruco::DetectorParameters::create();
    cv::aruco::detectMarkers(gray, board->dictionary, marker_corners, marker_ids, params, rejected);
    if (marker_ids.empty()) return view;
    cv::aruco::interpolateCornersCharuco(marker_corners, marker_ids, gray, board, view.corners, view.ids);
    // OpenCV 4.6 leaves the interpolated corners half a pixel off (measured:
    // +0.5 px in x and y on rendered boards; the marker corners come from
    // pixel-edge contours). Refine them again on the image, with a window
    // that stays inside the saddle point's four squares, clear of the
    // markers' edges (a window reaching them pulls the corner).
    if (view.corners.size() >= 2) {
      std::vector<float> nearest;
      for (std::size_t i = 0; i < view.corners.size(); ++i) {
        float best = 1e30f;
        for (std::size_t j = 0; j < view.corners.size(); ++j)
          if (i != j) best = std::min(best, static_cast<float>(cv::norm(view.corners[i] - view.corners[j])));
        nearest.push_back(best);
      }
      std::nth_element(nearest.begin(), nearest.begin() + static_cast<std::ptrdiff_t>(nearest.size() / 2), nearest.end());
      const double margin = (spec.square_m - spec.marker_m) / (2 * spec.square_m);  // of a square
      const int half = std::clamp(static_cast<int>(nearest[nearest.size() / 2] * margin * 0.75), 2, 12);
      cv::cornerSubPix(gray, view.corners, cv::Size(half, half), cv::Size(-1, -1),
                       cv::TermCriteria(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, 50, 1e-4));
    }
  } catch (const cv::Exception& e) {
    return makeError(ErrorCode::Internal, "opencv", std::string("board detection: ") + e.what());
  }
  return view;
}

Result<RigSolution> solveRig(const BoardSpec& spec, const std::vector<CameraViews>& cams, const SolveOptions& opt) {
  const auto board = makeBoard(spec);
  if (!board) return boardError("unknown dictionary " + spec.dictionary);
  const std::vector<cv::Point3d> corners3 = boardCorners(spec);
  const int ncam = static_cast<int>(cams.size());
  if (ncam == 0) return paramError("cameras", "no_cameras", "no cameras to calibrate");

  // 1. Per camera: intrinsics, distortion and board-to-camera poses.
  struct PerCamera {
    std::vector<const BoardView*> views;
    cv::Matx33d K;
    cv::Mat D;
    std::map<int, cv::Matx44d> board_to_cam;  // shot -> pose
    double rms = 0;
    bool k3_fixed = false;
  };
  std::vector<PerCamera> per(static_cast<std::size_t>(ncam));
  for (int c = 0; c < ncam; ++c) {
    PerCamera& pc = per[static_cast<std::size_t>(c)];
    const CameraViews& cv_ = cams[static_cast<std::size_t>(c)];
    std::vector<int> shots;
    for (const BoardView& v : cv_.views)
      if (static_cast<int>(v.ids.size()) >= opt.min_corners) {
        pc.views.push_back(&v);
        shots.push_back(v.shot);
      }
    if (static_cast<int>(pc.views.size()) < opt.min_views)
      return paramError("cameras", "board_not_found",
                        "camera " + cv_.id + ": board found in " + std::to_string(pc.views.size()) + " shot(s) (" +
                            shotList(shots) + "), need at least " + std::to_string(opt.min_views) + " with " +
                            std::to_string(opt.min_corners) + " corners");
    std::vector<cv::Mat> all_corners, all_ids;
    for (const BoardView* v : pc.views) {
      all_corners.push_back(cv::Mat(v->corners).clone());
      all_ids.push_back(cv::Mat(v->ids).clone());
    }
    cv::Mat K, D;
    std::vector<cv::Mat> rvecs, tvecs;
    try {
      // A first solve without k3 gives the focal length that decides whether
      // the field is wide enough to fit k3 at all.
      const cv::TermCriteria crit(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, 100, 1e-12);
      pc.rms = cv::aruco::calibrateCameraCharuco(all_corners, all_ids, board, cv::Size(cv_.width, cv_.height), K, D,
                                                 rvecs, tvecs, cv::CALIB_FIX_K3, crit);
      const double r_corner = std::hypot(cv_.width / 2.0, cv_.height / 2.0) /
                              std::sqrt(K.at<double>(0, 0) * K.at<double>(1, 1));
      pc.k3_fixed = r_corner < opt.min_radius_for_k3;
      if (!pc.k3_fixed)
        pc.rms = cv::aruco::calibrateCameraCharuco(all_corners, all_ids, board, cv::Size(cv_.width, cv_.height), K, D,
                                                   rvecs, tvecs, cv::CALIB_USE_INTRINSIC_GUESS, crit);
    } catch (const cv::Exception& e) {
      return paramError("cameras", "calibration_failed", "camera " + cv_.id + ": calibrateCameraCharuco: " + e.what());
    }
    pc.K = cv::Matx33d(K);
    pc.D = cv::Mat::zeros(1, 5, CV_64F);
    for (int k = 0; k < std::min(5, static_cast<int>(D.total())); ++k) pc.D.at<double>(k) = D.at<double>(k);
    for (std::size_t v = 0; v < pc.views.size(); ++v)
      pc.board_to_cam[pc.views[v]->shot] = toMatrix(cv::Vec3d(rvecs[v]), cv::Vec3d(tvecs[v]));
  }

  // 2. Initial camera and board poses in the rig frame, from the reference
  // shot outward: a camera is placed by a shot whose board is already placed,
  // and every placed camera places the boards it sees.
  std::map<int, cv::Matx44d> board_to_rig;
  std::vector<std::optional<cv::Matx44d>> rig_to_cam(static_cast<std::size_t>(ncam));
  board_to_rig[opt.reference_shot] = referenceBoardToRig(spec);
  bool any_ref = false;
  for (const auto& pc : per) any_ref = any_ref || pc.board_to_cam.count(opt.reference_shot);
  if (!any_ref)
    return paramError("reference_shot", "board_not_found",
                      "reference shot " + std::to_string(opt.reference_shot) +
                          ": no camera sees the board (choose another with --reference-shot)");
  for (bool progress = true; progress;) {
    progress = false;
    for (int c = 0; c < ncam; ++c) {
      auto& pc = per[static_cast<std::size_t>(c)];
      if (!rig_to_cam[static_cast<std::size_t>(c)]) {
        for (const auto& [shot, b2c] : pc.board_to_cam) {
          auto it = board_to_rig.find(shot);
          if (it == board_to_rig.end()) continue;
          rig_to_cam[static_cast<std::size_t>(c)] = b2c * inverse(it->second);
          progress = true;
          break;
        }
      }
      if (!rig_to_cam[static_cast<std::size_t>(c)]) continue;
      for (const auto& [shot, b2c] : pc.board_to_cam)
        if (!board_to_rig.count(shot)) {
          board_to_rig[shot] = inverse(*rig_to_cam[static_cast<std::size_t>(c)]) * b2c;
          progress = true;
        }
    }
  }
  for (int c = 0; c < ncam; ++c)
    if (!rig_to_cam[static_cast<std::size_t>(c)])
      return paramError("cameras", "no_overlap",
                        "camera " + cams[static_cast<std::size_t>(c)].id +
                            " never sees the board in a shot that a calibrated camera sees too: its pose in the rig "
                            "frame is unknown (shots " + [&] {
                              std::vector<int> s;
                              for (const auto& [shot, m] : per[static_cast<std::size_t>(c)].board_to_cam) s.push_back(shot);
                              return shotList(s);
                            }() + ")");

  // 3. Joint refinement: every camera's pose, intrinsics and distortion and
  // every non-reference board pose, minimising the reprojection error of all
  // corners in all views (dense normal equations: a rig has tens of cameras
  // and shots, not thousands).
  std::vector<int> board_shots;  // free board poses, in parameter order
  for (const auto& [shot, m] : board_to_rig)
    if (shot != opt.reference_shot) board_shots.push_back(shot);
  std::map<int, int> board_slot;
  for (std::size_t i = 0; i < board_shots.size(); ++i) board_slot[board_shots[i]] = static_cast<int>(i);
  const int P = ncam * kCamParams + static_cast<int>(board_shots.size()) * kBoardParams;
  Eigen::VectorXd x(P);
  for (int c = 0; c < ncam; ++c) {
    cv::Vec3d r, t;
    fromMatrix(*rig_to_cam[static_cast<std::size_t>(c)], r, t);
    const auto& pc = per[static_cast<std::size_t>(c)];
    double* p = x.data() + c * kCamParams;
    for (int k = 0; k < 3; ++k) p[k] = r[k], p[3 + k] = t[k];
    p[6] = pc.K(0, 0), p[7] = pc.K(1, 1), p[8] = pc.K(0, 2), p[9] = pc.K(1, 2);
    for (int k = 0; k < 5; ++k) p[10 + k] = pc.D.at<double>(k);
  }
  for (std::size_t i = 0; i < board_shots.size(); ++i) {
    cv::Vec3d r, t;
    fromMatrix(board_to_rig[board_shots[i]], r, t);
    double* p = x.data() + ncam * kCamParams + static_cast<int>(i) * kBoardParams;
    for (int k = 0; k < 3; ++k) p[k] = r[k], p[3 + k] = t[k];
  }
  cv::Vec3d ref_r, ref_t;
  fromMatrix(referenceBoardToRig(spec), ref_r, ref_t);

  struct Obs {
    int cam, shot;
    std::vector<cv::Point3d> X;
    std::vector<cv::Point2d> uv;
  };
  std::vector<Obs> obs;
  for (int c = 0; c < ncam; ++c)
    for (const BoardView* v : per[static_cast<std::size_t>(c)].views) {
      Obs o{c, v->shot, {}, {}};
      for (std::size_t k = 0; k < v->ids.size(); ++k) {
        const int id = v->ids[k];
        if (id < 0 || id >= static_cast<int>(corners3.size())) continue;
        o.X.push_back(corners3[static_cast<std::size_t>(id)]);
        o.uv.emplace_back(v->corners[k].x, v->corners[k].y);
      }
      obs.push_back(std::move(o));
    }

  // Residuals (and, when J is given, J^T J and J^T r) at parameters x.
  auto evaluate = [&](const Eigen::VectorXd& xp, Eigen::MatrixXd* JtJ, Eigen::VectorXd* Jtr,
                      std::vector<double>* cam_sq, std::vector<int>* cam_n) {
    double cost = 0;
    if (JtJ) JtJ->setZero(P, P), Jtr->setZero(P);
    for (const Obs& o : obs) {
      const double* cp = xp.data() + o.cam * kCamParams;
      const cv::Vec3d r2(cp[0], cp[1], cp[2]), t2(cp[3], cp[4], cp[5]);
      const bool fixed_board = o.shot == opt.reference_shot;
      const int bslot = fixed_board ? -1 : board_slot.at(o.shot);
      cv::Vec3d r1 = ref_r, t1 = ref_t;
      if (!fixed_board) {
        const double* bp = xp.data() + ncam * kCamParams + bslot * kBoardParams;
        r1 = {bp[0], bp[1], bp[2]}, t1 = {bp[3], bp[4], bp[5]};
      }
      cv::Mat r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2;
      cv::composeRT(r1, t1, r2, t2, r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2);
      const cv::Matx33d K(cp[6], 0, cp[8], 0, cp[7], cp[9], 0, 0, 1);
      const cv::Mat D = (cv::Mat_<double>(1, 5) << cp[10], cp[11], cp[12], cp[13], cp[14]);
      std::vector<cv::Point2d> proj;
      cv::Mat J;  // 2N x 15: r3, t3, fx fy, cx cy, k1 k2 p1 p2 k3
      if (JtJ)
        cv::projectPoints(o.X, r3, t3, K, D, proj, J);
      else
        cv::projectPoints(o.X, r3, t3, K, D, proj);
      const int n = static_cast<int>(o.X.size());
      Eigen::VectorXd res(2 * n);
      for (int k = 0; k < n; ++k) {
        res(2 * k) = proj[static_cast<std::size_t>(k)].x - o.uv[static_cast<std::size_t>(k)].x;
        res(2 * k + 1) = proj[static_cast<std::size_t>(k)].y - o.uv[static_cast<std::size_t>(k)].y;
        const double sq = res(2 * k) * res(2 * k) + res(2 * k + 1) * res(2 * k + 1);
        if (cam_sq) (*cam_sq)[static_cast<std::size_t>(o.cam)] += sq, (*cam_n)[static_cast<std::size_t>(o.cam)] += 1;
      }
      cost += res.squaredNorm();
      if (!JtJ) continue;
      auto E = [](const cv::Mat& m) {
        Eigen::MatrixXd e(m.rows, m.cols);
        for (int i = 0; i < m.rows; ++i)
          for (int j = 0; j < m.cols; ++j) e(i, j) = m.at<double>(i, j);
        return e;
      };
      const Eigen::MatrixXd Je = E(J);
      const Eigen::MatrixXd Jr3 = Je.leftCols(3), Jt3 = Je.middleCols(3, 3);
      const int nb = fixed_board ? 0 : kBoardParams;
      Eigen::MatrixXd Jl(2 * n, kCamParams + nb);
      Jl.leftCols(3) = Jr3 * E(dr3dr2) + Jt3 * E(dt3dr2);
      Jl.middleCols(3, 3) = Jr3 * E(dr3dt2) + Jt3 * E(dt3dt2);
      Jl.middleCols(6, 9) = Je.middleCols(6, 9);
      if (!fixed_board) {
        Jl.middleCols(kCamParams, 3) = Jr3 * E(dr3dr1) + Jt3 * E(dt3dr1);
        Jl.middleCols(kCamParams + 3, 3) = Jr3 * E(dr3dt1) + Jt3 * E(dt3dt1);
      }
      const Eigen::MatrixXd H = Jl.transpose() * Jl;
      const Eigen::VectorXd g = Jl.transpose() * res;
      const int ci = o.cam * kCamParams, bi = ncam * kCamParams + bslot * kBoardParams;
      JtJ->block(ci, ci, kCamParams, kCamParams) += H.topLeftCorner(kCamParams, kCamParams);
      Jtr->segment(ci, kCamParams) += g.head(kCamParams);
      if (!fixed_board) {
        JtJ->block(bi, bi, nb, nb) += H.bottomRightCorner(nb, nb);
        JtJ->block(ci, bi, kCamParams, nb) += H.topRightCorner(kCamParams, nb);
        JtJ->block(bi, ci, nb, kCamParams) += H.bottomLeftCorner(nb, kCamParams);
        Jtr->segment(bi, nb) += g.tail(nb);
      }
    }
    return cost;
  };

  std::vector<int> fixed;  // parameters held at their start (a k3 the field cannot show)
  for (int c = 0; c < ncam; ++c)
    if (per[static_cast<std::size_t>(c)].k3_fixed) fixed.push_back(c * kCamParams + 14);

  RigSolution sol;
  Eigen::MatrixXd JtJ;
  Eigen::VectorXd Jtr;
  double cost = evaluate(x, &JtJ, &Jtr, nullptr, nullptr);
  double lambda = 1e-3;
  for (int it = 0; it < opt.max_iterations; ++it) {
    sol.iterations = it + 1;
    Eigen::MatrixXd A = JtJ;
    for (int i = 0; i < P; ++i) A(i, i) += lambda * std::max(JtJ(i, i), 1e-12);
    Eigen::VectorXd g = -Jtr;
    for (int i : fixed) {  // held parameters: no step
      A.row(i).setZero(), A.col(i).setZero(), A(i, i) = 1, g(i) = 0;
    }
    const Eigen::VectorXd dx = A.ldlt().solve(g);
    if (!dx.allFinite()) break;
    const Eigen::VectorXd xn = x + dx;
    const double cn = evaluate(xn, nullptr, nullptr, nullptr, nullptr);
    if (cn < cost) {
      const double gain = (cost - cn) / std::max(cost, 1e-300);
      x = xn;
      cost = evaluate(x, &JtJ, &Jtr, nullptr, nullptr);
      lambda = std::max(lambda / 10, 1e-12);
      if (gain < 1e-12 || dx.norm() < 1e-12 * (x.norm() + 1e-12)) break;
    } else {
      lambda *= 10;
      if (lambda > 1e10) break;
    }
  }

  std::vector<double> cam_sq(static_cast<std::size_t>(ncam), 0.0);
  std::vector<int> cam_n(static_cast<std::size_t>(ncam), 0);
  cost = evaluate(x, nullptr, nullptr, &cam_sq, &cam_n);
  int total = 0;
  for (int n : cam_n) total += n;
  sol.rms_px = std::sqrt(cost / std::max(1, total));
  for (int c = 0; c < ncam; ++c) {
    const double* p = x.data() + c * kCamParams;
    CameraCalibration cc;
    cc.model.id = cams[static_cast<std::size_t>(c)].id;
    cc.model.width = cams[static_cast<std::size_t>(c)].width;
    cc.model.height = cams[static_cast<std::size_t>(c)].height;
    const cv::Matx44d m = toMatrix({p[0], p[1], p[2]}, {p[3], p[4], p[5]});
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) cc.model.R(i, j) = m(i, j);
      cc.model.t[i] = m(i, 3);
    }
    cc.model.fx = p[6], cc.model.fy = p[7], cc.model.cx = p[8], cc.model.cy = p[9];
    for (int k = 0; k < 5; ++k) cc.model.distortion[static_cast<std::size_t>(k)] = p[10 + k];
    cc.model.has_distortion = true;
    cc.rms_px = std::sqrt(cam_sq[static_cast<std::size_t>(c)] / std::max(1, cam_n[static_cast<std::size_t>(c)]));
    cc.single_rms_px = per[static_cast<std::size_t>(c)].rms;
    cc.views = static_cast<int>(per[static_cast<std::size_t>(c)].views.size());
    cc.k3_fixed = per[static_cast<std::size_t>(c)].k3_fixed;
    cc.corners = cam_n[static_cast<std::size_t>(c)];
    sol.cameras.push_back(std::move(cc));
  }
  sol.boards.push_back({opt.reference_shot, referenceBoardToRig(spec)});
  for (std::size_t i = 0; i < board_shots.size(); ++i) {
    const double* p = x.data() + ncam * kCamParams + static_cast<int>(i) * kBoardParams;
    sol.boards.push_back({board_shots[i], toMatrix({p[0], p[1], p[2]}, {p[3], p[4], p[5]})});
  }
  return sol;
}

json calibrationJson(const BoardSpec& board, int reference_shot, const RigSolution& s, const std::string& created) {
  json cams = json::array();
  for (const CameraCalibration& c : s.cameras) {
    json j = cameraToJson(c.model);
    j["rms_px"] = c.rms_px;
    j["views"] = c.views;
    if (c.k3_fixed) j["k3_fixed"] = true;  // k3 held at 0: the field is too narrow to show it
    cams.push_back(std::move(j));
  }
  json out = {{"format", "polarig.calibration/1"}, {"board", boardToJson(board)}, {"reference_shot", reference_shot},
              {"cameras", cams}};
  char id[32];
  std::snprintf(id, sizeof id, "fnv1a64:%016llx", static_cast<unsigned long long>(fnv1a(out.dump())));
  out["id"] = id;
  out["created"] = created;
  out["rms_px"] = s.rms_px;
  out["iterations"] = s.iterations;
  return out;
}

Result<CalibrateOutcome> calibrateTake(const fs::path& take_dir_in, const CalibrateOptions& opt) {
  const auto t0 = std::chrono::steady_clock::now();
  std::error_code ec;
  const fs::path take_dir = fs::absolute(take_dir_in, ec);
  const fs::path mpath = take_dir / "take.json";
  if (!fs::exists(mpath, ec))
    return makeError(ErrorCode::NotFound, "not_found", mpath.string() + ": no such file (not a take directory)");
  auto text = readFile(mpath);
  if (!text) return std::move(text).error();
  const json m = json::parse(text.value(), nullptr, false);
  if (m.is_discarded() || !m.is_object()) return paramError("take.json", "bad_manifest", "take.json: not a JSON object");

  BoardSpec board;
  if (opt.board) {
    board = *opt.board;
  } else {
    if (!m.contains("board"))
      return paramError("board", "no_board", "take.json has no \"board\": pass --board SPEC");
    auto b = boardFromJson(m.at("board"), "take.json board");
    if (!b) return std::move(b).error();
    board = b.value();
  }

  const json cams = m.value("cameras", json::array());
  if (!cams.is_array() || cams.empty())
    return paramError("take.json", "bad_manifest", "take.json: cameras is missing or empty");
  struct Cam {
    std::string id;
    int width = 0, height = 0, bit_depth = 16;
  };
  std::vector<Cam> cam_list;
  for (std::size_t i = 0; i < cams.size(); ++i) {
    const json& c = cams[i];
    const std::string where = "take.json cameras[" + std::to_string(i) + "]";
    if (!c.is_object() || !c.contains("id") || !c.at("id").is_string() || !c.value("width", json()).is_number_integer() ||
        !c.value("height", json()).is_number_integer())
      return paramError("take.json", "bad_manifest", where + ": id, width and height are required");
    cam_list.push_back({c.at("id").get<std::string>(), c.at("width").get<int>(), c.at("height").get<int>(),
                        c.value("bit_depth", 16)});
  }

  // Every non-superseded shot's frames (the last entry of an index wins).
  struct Job {
    std::size_t cam;
    int shot;
    std::string file;
  };
  std::map<std::pair<std::size_t, int>, std::string> files;
  const json shots = m.value("shots", json::array());
  if (!shots.is_array()) return paramError("take.json", "bad_manifest", "take.json: shots must be an array");
  for (std::size_t i = 0; i < shots.size(); ++i) {
    const json& s = shots[i];
    if (!s.is_object() || s.value("superseded", false)) continue;
    if (!s.contains("index") || !s.at("index").is_number_integer())
      return paramError("shots", "bad_manifest", "take.json shots[" + std::to_string(i) + "].index is missing");
    const int index = s.at("index").get<int>();
    for (const json& f : s.value("frames", json::array()))
      for (std::size_t c = 0; c < cam_list.size(); ++c)
        if (f.is_object() && f.value("camera", std::string()) == cam_list[c].id)
          files[{c, index}] = f.value("file", std::string());
  }
  std::vector<Job> jobs;
  for (const auto& [key, file] : files) jobs.push_back({key.first, key.second, file});
  if (jobs.empty()) return paramError("shots", "no_frames", "take.json names no frames");

  std::vector<std::optional<BoardView>> found(jobs.size());
  std::vector<std::optional<Error>> errors(jobs.size());
  std::atomic<std::size_t> next{0};
  auto work = [&] {
    for (std::size_t i; (i = next.fetch_add(1)) < jobs.size();) {
      const Job& j = jobs[i];
      const Cam& c = cam_list[j.cam];
      cv::Mat img;
      try {
        img = cv::imread((take_dir / j.file).string(), cv::IMREAD_UNCHANGED);
      } catch (const cv::Exception&) {
      }
      if (img.empty()) {
        errors[i] = makeError(fs::exists(take_dir / j.file, ec) ? ErrorCode::Storage : ErrorCode::NotFound,
                              "bad_image", j.file + ": cannot read image");
        continue;
      }
      if (img.cols != c.width || img.rows != c.height) {
        errors[i] = paramError("frames", "size_mismatch",
                               j.file + ": " + std::to_string(img.cols) + "x" + std::to_string(img.rows) +
                                   ", take.json says camera " + c.id + " is " + std::to_string(c.width) + "x" +
                                   std::to_string(c.height));
        continue;
      }
      auto v = detectBoard(img, board, c.bit_depth);
      if (!v) {
        errors[i] = std::move(v).error().context(j.file);
        continue;
      }
      v.value().shot = j.shot;
      found[i] = std::move(v).value();
    }
  };
  std::vector<std::thread> pool;
  for (int t = 1; t < std::max(1, opt.threads); ++t) pool.emplace_back(work);
  work();
  for (auto& t : pool) t.join();
  for (auto& e : errors)
    if (e) return std::move(*e);

  std::vector<CameraViews> views(cam_list.size());
  for (std::size_t c = 0; c < cam_list.size(); ++c)
    views[c] = {cam_list[c].id, cam_list[c].width, cam_list[c].height, {}};
  for (std::size_t i = 0; i < jobs.size(); ++i)
    if (found[i] && !found[i]->ids.empty()) views[jobs[i].cam].views.push_back(std::move(*found[i]));

  SolveOptions so;
  so.reference_shot = opt.reference_shot;
  auto sol = solveRig(board, views, so);
  if (!sol) return std::move(sol).error();

  CalibrateOutcome out;
  out.solution = std::move(sol).value();
  out.calibration = calibrationJson(board, opt.reference_shot, out.solution, isoNow());
  out.calibration["source"] = {{"take_dir", take_dir.string()}, {"take_id", m.value("take_id", "")}};
  out.file = opt.out ? fs::absolute(*opt.out, ec) : take_dir / "calibration.json";
  if (Status st = writeFileAtomic(out.file, out.calibration.dump(2) + "\n", true); !st) return std::move(st).error();
  out.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return out;
}

Result<CalibrationFile> readCalibration(const fs::path& file) {
  auto text = readFile(file);
  if (!text) return std::move(text).error();
  CalibrationFile cf;
  cf.json = json::parse(text.value(), nullptr, false);
  const std::string name = file.string();
  if (cf.json.is_discarded() || !cf.json.is_object() || cf.json.value("format", "") != "polarig.calibration/1")
    return paramError("calibration", "bad_calibration", name + ": not a polarig.calibration/1 file");
  cf.id = cf.json.value("id", "");
  const json cams = cf.json.value("cameras", json::array());
  if (!cams.is_array() || cams.empty()) return paramError("calibration", "bad_calibration", name + ": no cameras");
  for (std::size_t i = 0; i < cams.size(); ++i) {
    auto c = cameraFromJson(cams[i], name + " cameras[" + std::to_string(i) + "]");
    if (!c) return std::move(c).error();
    cf.cameras.push_back(std::move(c).value());
  }
  return cf;
}

Result<json> applyCalibration(const CalibrationFile& cal, const std::string& file, json& cameras) {
  for (json& c : cameras) {
    const std::string id = c.value("id", "");
    for (const CameraModel& m : cal.cameras) {
      if (m.id != id) continue;
      if (c.value("width", 0) != m.width || c.value("height", 0) != m.height)
        return paramError("calibration", "size_mismatch",
                          file + ": camera " + id + " was calibrated at " + std::to_string(m.width) + "x" +
                              std::to_string(m.height) + ", it now gives " + std::to_string(c.value("width", 0)) + "x" +
                              std::to_string(c.value("height", 0)));
      const json j = cameraToJson(m);
      for (const char* key : {"intrinsics", "distortion", "rotation", "translation"}) c[key] = j.at(key);
    }
  }
  return json{{"id", cal.id}, {"file", file}};
}

}  // namespace polarig::geometry
