// OpenCV's lens distortion model (k1, k2, p1, p2, k3 on normalised image
// coordinates), forward and inverse, for the sim cameras' pixel-to-ray mapping.
// Thread-safety: reentrant.
#pragma once

#include <array>

namespace polarig::sim {

struct LensModel {
  std::array<double, 5> k{0, 0, 0, 0, 0};  // k1, k2, p1, p2, k3

  bool identity() const { return k[0] == 0 && k[1] == 0 && k[2] == 0 && k[3] == 0 && k[4] == 0; }

  // Distorted normalised coordinates of the ideal (pinhole) point (x, y):
  // x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2), y_d likewise.
  std::array<double, 2> distort(double x, double y) const;

  // The ideal point that distorts to (xd, yd), by Newton's method to 1e-14
  // (exact for rendering; OpenCV's undistortPoints stops after 5 fixed-point
  // steps). False where it does not converge (the model folds over there).
  bool undistort(double xd, double yd, double& x, double& y) const;
};

}  // namespace polarig::sim
