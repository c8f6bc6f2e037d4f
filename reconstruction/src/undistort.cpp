#include "polarig/reconstruction/undistort.h"

#include <algorithm>
#include <vector>

#include <opencv2/calib3d.hpp>

namespace polarig::reconstruction {

cv::Mat undistortedGrid(int width, int height, double fx, double fy, double cx, double cy,
                        const std::array<double, 5>& dist) {
  cv::Mat grid(height, width, CV_32FC2);
  const bool distorted = std::any_of(dist.begin(), dist.end(), [](double d) { return d != 0; });
  if (!distorted || width < 2 || height < 2) {
    for (int y = 0; y < height; ++y) {
      auto* row = grid.ptr<cv::Vec2f>(y);
      const float yn = static_cast<float>((y - cy) / fy);
      for (int x = 0; x < width; ++x) row[x] = {static_cast<float>((x - cx) / fx), yn};
    }
    if (!distorted) return grid;
  }
  // Distortion is smooth: undistort a lattice every kStep pixels (the
  // iterative undistortPoints costs ~1 us a point, 12 s for 12 MP) and
  // interpolate bilinearly between (error below 1e-6 of the focal length).
  constexpr int kStep = 4;
  const int nx = (width - 1 + kStep - 1) / kStep + 1, ny = (height - 1 + kStep - 1) / kStep + 1;
  std::vector<cv::Point2f> src, dst;
  src.reserve(static_cast<std::size_t>(nx) * static_cast<std::size_t>(ny));
  for (int j = 0; j < ny; ++j)
    for (int i = 0; i < nx; ++i)
      src.emplace_back(static_cast<float>(std::min(i * kStep, width - 1)), static_cast<float>(std::min(j * kStep, height - 1)));
  const cv::Matx33d K(fx, 0, cx, 0, fy, cy, 0, 0, 1);
  const cv::Mat D = (cv::Mat_<double>(1, 5) << dist[0], dist[1], dist[2], dist[3], dist[4]);
  // Strong distortion needs more than the default 5 iterations near the corners.
  const cv::TermCriteria crit(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 30, 1e-10);
  cv::undistortPoints(src, dst, cv::Mat(K), D, cv::noArray(), cv::noArray(), crit);
  for (int y = 0; y < height; ++y) {
    const int j = std::min(y / kStep, ny - 2);
    const float y0 = src[static_cast<std::size_t>(j * nx)].y, y1 = src[static_cast<std::size_t>((j + 1) * nx)].y;
    const float fy_ = y1 > y0 ? (static_cast<float>(y) - y0) / (y1 - y0) : 0.f;
    auto* row = grid.ptr<cv::Vec2f>(y);
    for (int x = 0; x < width; ++x) {
      const int i = std::min(x / kStep, nx - 2);
      const std::size_t a = static_cast<std::size_t>(j * nx + i), b = a + static_cast<std::size_t>(nx);
      const float x0 = src[a].x, x1 = src[a + 1].x;
      const float fx_ = x1 > x0 ? (static_cast<float>(x) - x0) / (x1 - x0) : 0.f;
      const cv::Point2f top = dst[a] * (1 - fx_) + dst[a + 1] * fx_, bot = dst[b] * (1 - fx_) + dst[b + 1] * fx_;
      const cv::Point2f q = top * (1 - fy_) + bot * fy_;
      row[x] = {q.x, q.y};
    }
  }
  return grid;
}

}  // namespace polarig::reconstruction
