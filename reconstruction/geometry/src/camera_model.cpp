#include "polarig/geometry/camera_model.h"

#include <algorithm>
#include <cmath>
#include <vector>

#include "polarig/reconstruction/undistort.h"

namespace polarig::geometry {
namespace {

using nlohmann::json;

Error bad(const std::string& where, const std::string& msg) {
  return paramError("cameras", "bad_manifest", where + msg);
}

}  // namespace

bool CameraModel::distorted() const {
  for (double d : distortion)
    if (d != 0) return true;
  return false;
}

Result<CameraModel> cameraFromJson(const json& c, const std::string& where) {
  CameraModel m;
  if (!c.is_object() || !c.contains("id") || !c.at("id").is_string()) return bad(where, ".id is missing");
  m.id = c.at("id").get<std::string>();
  if (!c.contains("width") || !c.at("width").is_number_integer() || !c.contains("height") ||
      !c.at("height").is_number_integer())
    return bad(where, ".width/height are missing");
  m.width = c.at("width").get<int>();
  m.height = c.at("height").get<int>();
  if (m.width <= 0 || m.height <= 0) return bad(where, ": width and height must be positive");
  const json in = c.value("intrinsics", json());
  for (auto [key, out] : {std::pair{"fx", &m.fx}, {"fy", &m.fy}, {"cx", &m.cx}, {"cy", &m.cy}}) {
    if (!in.is_object() || !in.contains(key) || !in.at(key).is_number())
      return bad(where, std::string(".intrinsics.") + key + " is missing or not a number");
    *out = in.at(key).get<double>();
  }
  if (!(m.fx > 0) || !(m.fy > 0)) return bad(where, ".intrinsics: fx and fy must be positive");
  if (c.contains("distortion")) {
    const json& d = c.at("distortion");
    if (!d.is_array() || d.size() != 5) return bad(where, ".distortion must hold 5 numbers (k1 k2 p1 p2 k3)");
    for (std::size_t k = 0; k < 5; ++k) {
      if (!d[k].is_number()) return bad(where, ".distortion must hold 5 numbers (k1 k2 p1 p2 k3)");
      m.distortion[k] = d[k].get<double>();
    }
    m.has_distortion = true;
  }
  const json r = c.value("rotation", json()), t = c.value("translation", json());
  if (!r.is_array() || r.size() != 9) return bad(where, ".rotation must hold 9 numbers");
  if (!t.is_array() || t.size() != 3) return bad(where, ".translation must hold 3 numbers");
  for (std::size_t k = 0; k < 9; ++k) {
    if (!r[k].is_number()) return bad(where, ".rotation must hold 9 numbers");
    m.R.val[k] = r[k].get<double>();
  }
  for (std::size_t k = 0; k < 3; ++k) {
    if (!t[k].is_number()) return bad(where, ".translation must hold 3 numbers");
    m.t[static_cast<int>(k)] = t[k].get<double>();
  }
  const cv::Matx33d e = m.R * m.R.t() - cv::Matx33d::eye();
  if (cv::norm(e) > 1e-5 || cv::determinant(m.R) < 0) return bad(where, ".rotation is not a rotation");
  return m;
}

json cameraToJson(const CameraModel& c) {
  json rot = json::array(), tr = json::array();
  for (double v : c.R.val) rot.push_back(v);
  for (int k = 0; k < 3; ++k) tr.push_back(c.t[k]);
  return {{"id", c.id},
          {"width", c.width},
          {"height", c.height},
          {"intrinsics", {{"fx", c.fx}, {"fy", c.fy}, {"cx", c.cx}, {"cy", c.cy}}},
          {"distortion", c.distortion},
          {"rotation", rot},
          {"translation", tr}};
}

cv::Mat undistortedGrid(const CameraModel& c) {
  return reconstruction::undistortedGrid(c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.distortion);
}

}  // namespace polarig::geometry
