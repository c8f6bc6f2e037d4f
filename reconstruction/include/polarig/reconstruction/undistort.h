// Pixels to rays under OpenCV's lens distortion model (k1 k2 p1 p2 k3;
// SESSION_FORMAT.md "Calibration": everything that maps pixels to rays
// undistorts). Thread-safety: reentrant.
#pragma once

#include <array>

#include <opencv2/core.hpp>

namespace polarig::reconstruction {

// Undistorted normalised image coordinates (x/z, y/z in the camera frame) of
// every pixel centre, CV_32FC2 of height x width; pixel (u, v) has its centre
// at (u, v), OpenCV's convention. Without distortion this is (u - cx) / fx,
// (v - cy) / fy exactly.
cv::Mat undistortedGrid(int width, int height, double fx, double fy, double cx, double cy,
                        const std::array<double, 5>& distortion);

}  // namespace polarig::reconstruction
