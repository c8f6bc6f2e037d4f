// `polarig devices probe` for V4L2: what each /dev/video* says it is.
#include <fcntl.h>
#include <linux/videodev2.h>

#include <cerrno>
#include <cstring>

#include "polarig/drivers/v4l2/backends.h"

namespace polarig::drivers {
namespace {

using v4l2::fourccToString;
using v4l2::V4l2Io;

constexpr int kMaxFormats = 64;  // bounds on enumeration loops (a broken driver
constexpr int kMaxSizes = 64;    // could answer every index)

nlohmann::json capNames(std::uint32_t caps) {
  static const std::pair<std::uint32_t, const char*> kNames[] = {
      {V4L2_CAP_VIDEO_CAPTURE, "video_capture"},
      {V4L2_CAP_VIDEO_CAPTURE_MPLANE, "video_capture_mplane"},
      {V4L2_CAP_VIDEO_OUTPUT, "video_output"},
      {V4L2_CAP_VIDEO_M2M, "video_m2m"},
      {V4L2_CAP_META_CAPTURE, "meta_capture"},
      {V4L2_CAP_READWRITE, "readwrite"},
      {V4L2_CAP_STREAMING, "streaming"},
      {V4L2_CAP_EXT_PIX_FORMAT, "ext_pix_format"},
      {V4L2_CAP_TIMEPERFRAME, "timeperframe"},
      {V4L2_CAP_DEVICE_CAPS, "device_caps"}};
  nlohmann::json out = nlohmann::json::array();
  for (const auto& [bit, name] : kNames)
    if (caps & bit) out.push_back(name);
  return out;
}

std::string text(const __u8* s, std::size_t n) {
  return std::string(reinterpret_cast<const char*>(s),
                     strnlen(reinterpret_cast<const char*>(s), n));
}

nlohmann::json probeOne(V4l2Io& io, const std::string& path) {
  nlohmann::json d = {
      {"path", path}, {"resolved", io.resolve(path)}, {"aliases", io.aliases(path)}};
  const int fd = io.open(path, O_RDWR | O_NONBLOCK);
  if (fd < 0) {
    d["error"] = std::string("cannot open: ") + std::strerror(errno);
    return d;
  }
  v4l2_capability cap{};
  if (io.ioctl(fd, VIDIOC_QUERYCAP, &cap) < 0) {
    d["error"] = std::string("VIDIOC_QUERYCAP failed: ") + std::strerror(errno);
    io.close(fd);
    return d;
  }
  const std::uint32_t caps =
      (cap.capabilities & V4L2_CAP_DEVICE_CAPS) ? cap.device_caps : cap.capabilities;
  d["driver"] = text(cap.driver, sizeof cap.driver);
  d["card"] = text(cap.card, sizeof cap.card);
  d["bus"] = text(cap.bus_info, sizeof cap.bus_info);
  d["version"] = std::to_string((cap.version >> 16) & 0xFF) + "." +
                 std::to_string((cap.version >> 8) & 0xFF) + "." +
                 std::to_string(cap.version & 0xFF);
  d["capabilities"] = capNames(caps);
  const bool usable = (caps & V4L2_CAP_VIDEO_CAPTURE) && (caps & V4L2_CAP_STREAMING);
  d["usable"] = usable;  // what the "v4l2" back end needs
  nlohmann::json formats = nlohmann::json::array();
  if (caps & V4L2_CAP_VIDEO_CAPTURE) {
    for (int i = 0; i < kMaxFormats; ++i) {
      v4l2_fmtdesc f{};
      f.index = static_cast<__u32>(i);
      f.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      if (io.ioctl(fd, VIDIOC_ENUM_FMT, &f) < 0) break;
      nlohmann::json sizes = nlohmann::json::array();
      for (int k = 0; k < kMaxSizes; ++k) {
        v4l2_frmsizeenum s{};
        s.index = static_cast<__u32>(k);
        s.pixel_format = f.pixelformat;
        if (io.ioctl(fd, VIDIOC_ENUM_FRAMESIZES, &s) < 0) break;
        if (s.type == V4L2_FRMSIZE_TYPE_DISCRETE) {
          sizes.push_back({s.discrete.width, s.discrete.height});
        } else {  // stepwise / continuous: one entry says the range
          sizes.push_back({{"min", {s.stepwise.min_width, s.stepwise.min_height}},
                           {"max", {s.stepwise.max_width, s.stepwise.max_height}},
                           {"step", {s.stepwise.step_width, s.stepwise.step_height}}});
          break;
        }
      }
      formats.push_back({{"fourcc", fourccToString(f.pixelformat)},
                         {"description", text(f.description, sizeof f.description)},
                         {"sizes", sizes}});
    }
  }
  d["formats"] = formats;
  io.close(fd);
  return d;
}

}  // namespace

nlohmann::json probeV4l2(V4l2Io& io) {
  nlohmann::json out = nlohmann::json::array();
  for (const std::string& path : io.listDevices()) out.push_back(probeOne(io, path));
  return out;
}

nlohmann::json probeV4l2() { return probeV4l2(*v4l2::systemV4l2Io()); }

}  // namespace polarig::drivers
