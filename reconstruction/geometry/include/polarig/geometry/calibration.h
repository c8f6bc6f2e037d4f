// Rig calibration from a ChArUco take (SESSION_FORMAT.md "Calibration"):
// per camera, corners detected in every shot and intrinsics plus distortion
// from calibrateCameraCharuco; then every camera's pose in the rig frame from
// one joint Levenberg-Marquardt refinement over all views (camera poses,
// intrinsics and distortion, and one board pose per shot), the rig frame fixed
// by the reference shot's board pose. `polarig calibrate` is calibrateTake().
// Thread-safety: reentrant.
#pragma once

#include <filesystem>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "polarig/common/result.h"
#include "polarig/geometry/camera_model.h"

namespace polarig::geometry {

// take.json "board": {"type": "charuco", squares_x, squares_y, square_m,
// marker_m, dictionary} (dictionary names as OpenCV's, e.g. DICT_5X5_100).
struct BoardSpec {
  int squares_x = 0, squares_y = 0;
  double square_m = 0, marker_m = 0;
  std::string dictionary;
};
Result<BoardSpec> boardFromJson(const nlohmann::json& j, const std::string& where);
// --board: the JSON object above, or the short form "7x5:0.04:0.03:DICT_5X5_100"
// (squares_x x squares_y : square_m : marker_m : dictionary).
Result<BoardSpec> parseBoardSpec(const std::string& text);
nlohmann::json boardToJson(const BoardSpec& b);
// The chessboard corners (charuco ids 0..) in the board frame, metres:
// OpenCV's layout (x along squares_x, y along squares_y, z into the board).
std::vector<cv::Point3d> boardCorners(const BoardSpec& b);

// The board seen by one camera in one shot.
struct BoardView {
  int shot = 0;  // protocol index
  std::vector<cv::Point2f> corners;
  std::vector<int> ids;
};

// ChArUco corners in one image (8- or 16-bit mono; `bit_depth` scales 16-bit
// ones). Empty when the board is not found. Throws nothing.
Result<BoardView> detectBoard(const cv::Mat& image, const BoardSpec& board, int bit_depth);

struct CameraViews {
  std::string id;
  int width = 0, height = 0;
  std::vector<BoardView> views;  // only views with enough corners
};

struct CameraCalibration {
  CameraModel model;
  double rms_px = 0;         // after the joint refinement, over this camera's corners
  double single_rms_px = 0;  // calibrateCameraCharuco's own, before it
  int views = 0;             // shots whose board this camera used
  int corners = 0;
  bool k3_fixed = false;     // k3 held at 0 (SolveOptions::min_radius_for_k3)
};

struct SolveOptions {
  int reference_shot = 0;
  int min_views = 4;       // per camera, for calibrateCameraCharuco
  int min_corners = 8;     // per view
  int max_iterations = 100;
  // k3 (the r^6 term) is fitted only when the lens is wide enough to show
  // it: when the frame's corner lies at a normalised radius below this
  // (r = half-diagonal / focal length), k3 stays 0. Over a narrow field r^6
  // is tiny (0.22 on the embedded rig: r^6 = 1e-4), so a free k3 only
  // trades with k2 and the principal point (measured: 1.3-3.4 px off).
  double min_radius_for_k3 = 0.3;
};

struct RigSolution {
  std::vector<CameraCalibration> cameras;
  std::vector<std::pair<int, cv::Matx44d>> boards;  // shot -> board-to-rig transform
  int iterations = 0;
  double rms_px = 0;  // all cameras
};

// The solve on detected corners (tests feed it projected corners directly).
// Errors (InvalidParams, one line): a camera with too few views, the
// reference shot seen by no camera, a camera that never sees the board in a
// shot another posed camera sees.
Result<RigSolution> solveRig(const BoardSpec& board, const std::vector<CameraViews>& cameras,
                             const SolveOptions& options);

struct CalibrateOptions {
  std::optional<BoardSpec> board;  // overrides take.json "board"
  int reference_shot = 0;
  std::optional<std::filesystem::path> out;  // default TAKE_DIR/calibration.json
  int threads = 2;                           // corner detection
};

struct CalibrateOutcome {
  std::filesystem::path file;
  nlohmann::json calibration;  // what was written
  RigSolution solution;
  double seconds = 0;
};

// Reads TAKE_DIR/take.json and its frames, writes the calibration file
// atomically (nothing on error). Errors name the shot, camera or file.
Result<CalibrateOutcome> calibrateTake(const std::filesystem::path& take_dir, const CalibrateOptions& options);

// The calibration file's JSON (format polarig.calibration/1, `id` a content
// hash). `created` is an ISO-8601 UTC time.
nlohmann::json calibrationJson(const BoardSpec& board, int reference_shot, const RigSolution& s,
                               const std::string& created);

// A calibration file, read back: its cameras, with the file's id.
struct CalibrationFile {
  std::string id;
  std::vector<CameraModel> cameras;
  nlohmann::json json;
};
Result<CalibrationFile> readCalibration(const std::filesystem::path& file);

// The rig config names a calibration file: copies each camera's calibration
// into take.json-style `cameras` (intrinsics, distortion, rotation,
// translation; matched by id; cameras the file lacks stay as they are) and
// returns {id, file} for take.json "calibration". Errors: a camera whose
// width/height differ from the file's.
Result<nlohmann::json> applyCalibration(const CalibrationFile& cal, const std::string& file, nlohmann::json& cameras);

}  // namespace polarig::geometry
