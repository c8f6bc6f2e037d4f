// A ChArUco calibration board in the simulated world: its printed face
// (OpenCV's own drawing of the board), the pose list the simulated operator
// moves it through, and its image through a sim camera (lens included).
// Thread-safety: reentrant (immutable after construction).
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include "polarig/common/pattern.h"
#include "polarig/common/result.h"
#include "polarig/drivers/camera.h"

namespace polarig::sim {

// X_rig = R X_board + t. The board frame (SESSION_FORMAT.md 1.1): origin at
// the board's centre, +x along squares_x, +y up the printed face, +z out of
// the printed face. OpenCV 4.6's ChArUco object points have their origin at
// the print's top-left corner, y down the print and z into it:
// X_board = diag(1, -1, -1) (X_opencv - (squares_x, squares_y) * square_m / 2).
struct BoardPose {
  std::array<double, 9> rotation{1, 0, 0, 0, 1, 0, 0, 0, 1};  // row-major
  Vec3 translation{0, 0, 0};                                 // metres
};

// Deterministic pose list: pose i of the first `count` (cycling after 30).
// Pose 0 is the identity: the board at the origin, facing +z, upright. The
// others tilt it up to 45 degrees about x, y or both, roll it up to 30, move
// it into the corners of the embedded sim rig's frames (partly outside them)
// and from 150 mm farther to 250 mm nearer (board.cpp says why).
std::vector<BoardPose> boardPoses(int count);

class BoardModel {
 public:
  static constexpr double kBlack = 0.04, kWhite = 0.85;  // diffuse albedo of the print
  // Draws the board with OpenCV's aruco module, 100 texels per square and a
  // white margin of half a square. Fails on a dictionary OpenCV lacks.
  static Result<BoardModel> make(const BoardSpec& spec);

  const BoardSpec& spec() const { return spec_; }
  double widthM() const;   // with the margin
  double heightM() const;
  // Albedo at board-frame (x, y) in metres; false off the board.
  bool albedo(double x, double y, double& out) const;

 private:
  BoardSpec spec_;
  double texel_m_ = 0;
  int cols_ = 0, rows_ = 0;
  std::vector<std::uint8_t> white_;  // 1 where the print is white, row-major, row 0 at the top
};

// Undistorted normalised image coordinates of every pixel corner of a camera,
// (width + 1) x (height + 1), row-major: the lens, inverted once per camera.
struct PixelCorners {
  int width = 0, height = 0;
  std::vector<double> x, y;
  std::vector<std::uint8_t> ok;  // 0 where the lens model has no inverse
  static PixelCorners build(const drivers::CameraCalibration& cal);
};

// The board's albedo as camera `cal` sees it at `pose`, one value per pixel
// (row-major, 0 where the board is not seen), each the mean over up to
// `supersample`^2 rays across the pixel (pixels whose centre and corners see
// one colour take the centre's). Sub-pixel rays interpolate `corners` (the
// lens is smooth at a pixel's scale: under 1e-6 px of error).
std::vector<float> renderBoard(const BoardModel& board, const BoardPose& pose,
                               const drivers::CameraCalibration& cal, const PixelCorners& corners,
                               int supersample);

}  // namespace polarig::sim
