// The "v4l2" camera's params, checked at config time (errors name the field).
#pragma once

#include <cstdint>
#include <optional>
#include <string>

#include "polarig/drivers/registry.h"

namespace polarig::drivers::v4l2 {

// Which free-running frame answers a pulse (docs/backends/v4l2.md).
enum class CaptureRule { NextExposure, ContainingExposure };

struct V4l2Params {
  std::string device;
  std::uint32_t fourcc = 0;  // GREY, Y16 or YUYV
  double fps = 30;
  std::optional<double> exposure_us;  // unset: automatic exposure left alone
  int buffers = 4;
  TimeNs frame_timeout_ns = 1 * kSecond;
  CaptureRule rule = CaptureRule::NextExposure;
  int bit_depth = 8;  // 8 for GREY/YUYV; Y16: significant bits, left-justified
};

Result<V4l2Params> parseV4l2Params(const DeviceConfig& c);

}  // namespace polarig::drivers::v4l2
