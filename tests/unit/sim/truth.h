// Decoding a sim camera's ground truth attachments for the tests.
#pragma once

#include <map>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>

#include "polarig/drivers/camera.h"

namespace polarig::sim::test {

struct Truth {
  cv::Mat normal;    // CV_32FC3, channels (z, y, x) as OpenCV's B, G, R
  cv::Mat albedo;    // CV_32FC1
  cv::Mat specular;  // CV_32FC1
  cv::Mat mask;      // CV_8UC1
  std::map<std::string, std::string> files;
};

inline cv::Mat decode(const std::string& bytes) {
  std::vector<uchar> buf(bytes.begin(), bytes.end());
  return cv::imdecode(buf, cv::IMREAD_UNCHANGED);
}

inline Truth loadTruth(const std::vector<drivers::Attachment>& files, const std::string& cam) {
  Truth t;
  for (const auto& a : files) t.files[a.relative_path] = a.bytes;
  const std::string d = "truth/" + cam + "/";
  if (t.files.count(d + "normal.exr")) t.normal = decode(t.files[d + "normal.exr"]);
  if (t.files.count(d + "albedo_diffuse.exr")) t.albedo = decode(t.files[d + "albedo_diffuse.exr"]);
  if (t.files.count(d + "albedo_specular.exr"))
    t.specular = decode(t.files[d + "albedo_specular.exr"]);
  if (t.files.count(d + "mask.png")) t.mask = decode(t.files[d + "mask.png"]);
  return t;
}

}  // namespace polarig::sim::test
