#include "params.h"

#include <linux/videodev2.h>

#include <cmath>
#include <set>

#include "polarig/drivers/v4l2/io.h"

namespace polarig::drivers::v4l2 {
namespace {

class Reader {
 public:
  explicit Reader(const DeviceConfig& c) : c_(c) {}
  std::string field(const std::string& key) const { return c_.where + ".params." + key; }
  Error bad(const std::string& key, const std::string& what) const {
    return paramError(field(key), "bad_value", c_.where + ": params." + key + " " + what);
  }
  bool has(const char* key) const { return c_.params.is_object() && c_.params.contains(key); }

  Status number(const char* key, double& out, double lo, double hi) const {
    if (!has(key)) return {};
    const auto& v = c_.params.at(key);
    if (!v.is_number()) return bad(key, "must be a number");
    const double d = v.get<double>();
    if (!(d >= lo && d <= hi)) return bad(key, "must be in " + fmt(lo) + ".." + fmt(hi));
    out = d;
    return {};
  }
  Status integer(const char* key, int& out, int lo, int hi) const {
    double d = out;
    if (Status st = number(key, d, lo, hi); !st) return st;
    if (std::floor(d) != d) return bad(key, "must be a whole number");
    out = static_cast<int>(d);
    return {};
  }
  Status text(const char* key, std::string& out) const {
    if (!has(key)) return {};
    const auto& v = c_.params.at(key);
    if (!v.is_string()) return bad(key, "must be a string");
    out = v.get<std::string>();
    return {};
  }

 private:
  static std::string fmt(double v) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%g", v);
    return buf;
  }
  const DeviceConfig& c_;
};

}  // namespace

Result<V4l2Params> parseV4l2Params(const DeviceConfig& c) {
  Reader r(c);
  V4l2Params p;
  if (!c.params.is_object())
    return paramError(c.where + ".params", "bad_type", c.where + ": params must be an object");
  static const std::set<std::string> kKnown = {
      "device",  "pixel_format",     "width",        "height",   "fps", "exposure_us",
      "buffers", "frame_timeout_ms", "capture_rule", "bit_depth"};
  for (const auto& [k, v] : c.params.items())
    if (!kKnown.count(k))
      return paramError(r.field(k), "unknown_param",
                        c.where + ": unknown param \"" + k +
                            "\" for a v4l2 camera (known: device, pixel_format, "
                            "width, height, fps, exposure_us, buffers, frame_timeout_ms, "
                            "capture_rule, bit_depth)");
  if (Status st = r.text("device", p.device); !st) return std::move(st).error();
  if (p.device.empty())
    return paramError(r.field("device"), "missing",
                      c.where + ": a v4l2 camera needs params.device");

  std::string fmt = "GREY";
  if (Status st = r.text("pixel_format", fmt); !st) return std::move(st).error();
  if (fmt == "GREY")
    p.fourcc = V4L2_PIX_FMT_GREY;
  else if (fmt == "Y16 " || fmt == "Y16")
    p.fourcc = V4L2_PIX_FMT_Y16;
  else if (fmt == "YUYV")
    p.fourcc = V4L2_PIX_FMT_YUYV;
  else
    return r.bad("pixel_format", "must be \"GREY\", \"Y16 \" or \"YUYV\" (got \"" + fmt + "\")");

  const auto& cal = c.calibration;
  if (cal.width <= 0 || cal.height <= 0)
    return paramError(c.where + ".calibration", "bad_calibration",
                      c.where + ": a v4l2 camera needs calibration width and height");
  for (const char* key : {"width", "height"}) {
    int v = 0;
    if (Status st = r.integer(key, v, 1, 65535); !st) return std::move(st).error();
    const int want = std::string(key) == "width" ? cal.width : cal.height;
    if (r.has(key) && v != want)
      return r.bad(key, "is " + std::to_string(v) + " but the calibration says " +
                            std::to_string(want) + " (they must match)");
  }
  if (Status st = r.number("fps", p.fps, 0.1, 1000); !st) return std::move(st).error();
  if (r.has("exposure_us")) {
    double x = 0;
    if (Status st = r.number("exposure_us", x, 100, 10'000'000); !st) return std::move(st).error();
    p.exposure_us = x;
  }
  if (Status st = r.integer("buffers", p.buffers, 2, 32); !st) return std::move(st).error();
  double timeout_ms = 1000;
  if (Status st = r.number("frame_timeout_ms", timeout_ms, 10, 60'000); !st)
    return std::move(st).error();
  p.frame_timeout_ns = msToNs(timeout_ms);
  std::string rule = "next_exposure";
  if (Status st = r.text("capture_rule", rule); !st) return std::move(st).error();
  if (rule == "next_exposure")
    p.rule = CaptureRule::NextExposure;
  else if (rule == "containing_exposure")
    p.rule = CaptureRule::ContainingExposure;
  else
    return r.bad("capture_rule", "must be \"next_exposure\" or \"containing_exposure\"");

  p.bit_depth = p.fourcc == V4L2_PIX_FMT_Y16 ? 16 : 8;
  if (r.has("bit_depth")) {
    if (p.fourcc != V4L2_PIX_FMT_Y16)
      return r.bad("bit_depth", "applies to \"Y16 \" only (GREY and YUYV are 8 bits)");
    if (Status st = r.integer("bit_depth", p.bit_depth, 9, 16); !st) return std::move(st).error();
  }
  return p;
}

}  // namespace polarig::drivers::v4l2
