#include "polarig/sim/lens.h"

#include <cmath>

namespace polarig::sim {

std::array<double, 2> LensModel::distort(double x, double y) const {
  const double r2 = x * x + y * y;
  const double radial = 1 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]));
  return {x * radial + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x),
          y * radial + k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y};
}

bool LensModel::undistort(double xd, double yd, double& x, double& y) const {
  x = xd;
  y = yd;
  if (identity()) return true;
  const double k1 = k[0], k2 = k[1], p1 = k[2], p2 = k[3], k3 = k[4];
  for (int it = 0; it < 50; ++it) {
    const double r2 = x * x + y * y;
    const double radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3));
    const double g = 2 * k1 + r2 * (4 * k2 + 6 * k3 * r2);  // d radial / d(x or y), over x or y
    const auto d = distort(x, y);
    const double ex = d[0] - xd, ey = d[1] - yd;
    // Jacobian of distort().
    const double a = radial + g * x * x + 2 * p1 * y + 6 * p2 * x;
    const double b = g * x * y + 2 * p1 * x + 2 * p2 * y;
    const double c = b;
    const double e = radial + g * y * y + 6 * p1 * y + 2 * p2 * x;
    const double det = a * e - b * c;
    if (!(std::abs(det) > 1e-12)) return false;
    const double sx = (e * ex - b * ey) / det, sy = (a * ey - c * ex) / det;
    x -= sx;
    y -= sy;
    if (std::abs(sx) + std::abs(sy) < 1e-14) {
      const auto back = distort(x, y);
      return std::abs(back[0] - xd) + std::abs(back[1] - yd) < 1e-12;
    }
  }
  return false;
}

}  // namespace polarig::sim
