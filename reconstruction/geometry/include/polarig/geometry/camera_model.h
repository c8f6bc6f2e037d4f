// A calibrated camera: pinhole intrinsics, OpenCV lens distortion (k1 k2 p1 p2
// k3) and the rig-to-camera pose (SESSION_FORMAT.md "The rig frame",
// "Calibration"), read from and written to take.json / calibration files.
// Thread-safety: reentrant (plain values).
#pragma once

#include <array>
#include <string>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "polarig/common/result.h"

namespace polarig::geometry {

struct CameraModel {
  std::string id;
  int width = 0, height = 0;
  double fx = 1, fy = 1, cx = 0, cy = 0;
  std::array<double, 5> distortion{0, 0, 0, 0, 0};  // k1 k2 p1 p2 k3
  bool has_distortion = false;                       // the source named "distortion"
  cv::Matx33d R = cv::Matx33d::eye();                // X_cam = R X_rig + t
  cv::Vec3d t{0, 0, 0};

  cv::Matx33d K() const { return {fx, 0, cx, 0, fy, cy, 0, 0, 1}; }
  cv::Mat distCoeffs() const { return cv::Mat(1, 5, CV_64F, const_cast<double*>(distortion.data())).clone(); }
  bool distorted() const;  // any coefficient non-zero
  cv::Vec3d centre() const { return -(R.t() * t); }  // camera centre, rig frame
  cv::Vec3d axis() const { return R.t() * cv::Vec3d(0, 0, 1); }  // optical axis, rig frame
};

// take.json `cameras[i]` or a calibration file's camera. `where` prefixes
// messages ("take.json cameras[1]"). Errors: InvalidParams naming the field.
Result<CameraModel> cameraFromJson(const nlohmann::json& j, const std::string& where);
// {id, width, height, intrinsics, distortion, rotation, translation}
nlohmann::json cameraToJson(const CameraModel& c);

// Undistorted normalised image coordinates (x/z, y/z in the camera frame) of
// every pixel centre: CV_32FC2, width x height. Pixel (u, v) has its centre at
// (u, v) (OpenCV's convention, the one calibrateCamera fits).
cv::Mat undistortedGrid(const CameraModel& c);

// Unit view ray in the rig frame through an undistorted normalised point.
inline cv::Vec3d rigRay(const CameraModel& c, double xn, double yn) {
  return cv::normalize(c.R.t() * cv::Vec3d(xn, yn, 1));
}

}  // namespace polarig::geometry
