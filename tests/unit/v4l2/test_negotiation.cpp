// Capability and format negotiation against a mocked UVC camera: what is
// accepted, what the driver adjusts (an error naming asked and given), what
// is missing, and the params checked at config time.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "v4l2_rig.h"

namespace polarig::drivers::v4l2 {
namespace {

using test::baseParams;
using test::calibration;
using test::V4l2Rig;
using ::testing::HasSubstr;

TEST(V4l2Negotiation, AcceptsWhatTheDriverReallySet) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p.erase("buffers");  // the default, 4
  Status st = r.buildAndOpen(p);
  ASSERT_TRUE(st.ok()) << st.error().message;
  EXPECT_EQ(r.cam->state(), DeviceState::Ok);
  const auto s = r.io->stats(test::kDev);
  EXPECT_EQ(s.fourcc, static_cast<std::uint32_t>(V4L2_PIX_FMT_GREY));
  EXPECT_EQ(s.width, 160u);
  EXPECT_EQ(s.height, 120u);
  EXPECT_DOUBLE_EQ(s.fps, 100);
  EXPECT_EQ(s.exposure_auto, V4L2_EXPOSURE_MANUAL);
  EXPECT_EQ(s.exposure_abs, 20);  // 2000 us in 100 us units
  EXPECT_EQ(s.mapped, 4);
  const CameraModel m = r.cam->model();
  EXPECT_EQ(m.calibration.width, 160);
  EXPECT_EQ(m.bit_depth, 8);
  EXPECT_EQ(m.exposure_ns, 2 * kMillisecond);
  EXPECT_EQ(m.trigger_to_exposure_ns, 10 * kMillisecond);  // next exposure: up to a frame later
  EXPECT_EQ(m.frameBytes(), 160u * 120u * 2u);
  const auto info = r.cam->describe()["info"];
  EXPECT_EQ(info["trigger"], "software-capture (UVC has no trigger input)");
  EXPECT_EQ(info["model"], "Mock UVC Camera");
  EXPECT_EQ(info["driver"], "uvcvideo");
  EXPECT_EQ(info["pixel_format"], "GREY");
  EXPECT_EQ(info["capture_rule"], "next_exposure");
  EXPECT_DOUBLE_EQ(info["exposure_us"].get<double>(), 2000.0);
}

TEST(V4l2Negotiation, SizeAdjustedByTheDriverIsAnErrorNamingBoth) {
  V4l2Rig r;
  Status st = r.buildAndOpen(baseParams(), calibration(100, 80));
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "format_rejected");
  EXPECT_EQ(st.error().device, "uvc0");
  EXPECT_THAT(st.error().message, HasSubstr("asked /dev/video0 for 100x80 GREY"));
  EXPECT_THAT(st.error().message, HasSubstr("the driver set 64x48 GREY"));
  EXPECT_EQ(r.cam->state(), DeviceState::Fault);
  EXPECT_EQ(r.io->stats(test::kDev).open_fds, 0);  // nothing left open
}

TEST(V4l2Negotiation, FormatTheCameraDoesNotOfferIsNamed) {
  mock::MockUvcSpec spec;
  spec.formats = {{V4L2_PIX_FMT_YUYV, "YUYV 4:2:2", {{160, 120}}}};
  V4l2Rig r(spec);
  Status st = r.buildAndOpen();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "format_unsupported");
  EXPECT_THAT(st.error().message,
              HasSubstr("does not offer pixel_format \"GREY\"; it offers \"YUYV\""));
}

TEST(V4l2Negotiation, MissingStreamingCapability) {
  mock::MockUvcSpec spec;
  spec.device_caps = V4L2_CAP_VIDEO_CAPTURE | V4L2_CAP_READWRITE;
  V4l2Rig r(spec);
  Status st = r.buildAndOpen();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "unsupported_device");
  EXPECT_THAT(st.error().message, HasSubstr("lacks STREAMING"));
  EXPECT_THAT(st.error().message, HasSubstr("Mock UVC Camera"));
}

TEST(V4l2Negotiation, MissingCaptureCapability) {
  mock::MockUvcSpec spec;
  spec.device_caps = V4L2_CAP_META_CAPTURE | V4L2_CAP_STREAMING;  // a UVC metadata node
  V4l2Rig r(spec);
  Status st = r.buildAndOpen();
  ASSERT_FALSE(st.ok());
  EXPECT_THAT(st.error().message, HasSubstr("lacks VIDEO_CAPTURE"));
  EXPECT_THAT(st.error().message, HasSubstr("lacks VIDEO_CAPTURE;"));  // STREAMING is there
}

TEST(V4l2Negotiation, FrameRateAdjustedIsAnError) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p["fps"] = 50;
  p.erase("exposure_us");
  Status st = r.buildAndOpen(p);
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "fps_rejected");
  EXPECT_THAT(st.error().message, HasSubstr("fps 50, the driver set 60"));
}

TEST(V4l2Negotiation, ExposureRoundedByTheDriverIsAnError) {
  mock::MockUvcSpec spec;
  spec.exposure_step = 10;
  V4l2Rig r(spec);
  nlohmann::json p = baseParams();
  p["exposure_us"] = 2500;
  Status st = r.buildAndOpen(p);
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "exposure_rejected");
  EXPECT_THAT(st.error().message, HasSubstr("exposure 2500 us, the driver set 2100 us"));
}

TEST(V4l2Negotiation, ExposureOutsideTheRangeIsNamed) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p["exposure_us"] = 600000;
  p["fps"] = 15;
  Status st = r.buildAndOpen(p);
  ASSERT_FALSE(st.ok());
  EXPECT_THAT(st.error().message, HasSubstr("outside /dev/video0's range 100..500000 us"));
}

TEST(V4l2Negotiation, ExposureLongerThanAFrameIsAnError) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p["exposure_us"] = 20000;  // 100 fps frames are 10 ms
  Status st = r.buildAndOpen(p);
  ASSERT_FALSE(st.ok());
  EXPECT_THAT(st.error().message, HasSubstr("longer than a frame"));
}

TEST(V4l2Negotiation, NoExposureControl) {
  mock::MockUvcSpec spec;
  spec.exposure_control = false;
  V4l2Rig r(spec);
  Status st = r.buildAndOpen();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "exposure_unsupported");
  EXPECT_THAT(st.error().message, HasSubstr("V4L2_CID_EXPOSURE_AUTO"));
}

TEST(V4l2Negotiation, AutomaticExposureIsLeftAloneAndSaidSo) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p.erase("exposure_us");
  Status st = r.buildAndOpen(p);
  ASSERT_TRUE(st.ok()) << st.error().message;
  EXPECT_EQ(r.io->stats(test::kDev).exposure_auto, V4L2_EXPOSURE_APERTURE_PRIORITY);
  EXPECT_EQ(r.cam->model().exposure_ns, 10 * kMillisecond);  // a whole frame assumed
  const auto info = r.cam->describe()["info"];
  EXPECT_TRUE(info["exposure_us"].is_null());
  EXPECT_THAT(info["exposure"].get<std::string>(), HasSubstr("automatic"));
}

TEST(V4l2Negotiation, TooFewBuffersGranted) {
  mock::MockUvcSpec spec;
  spec.max_buffers = 1;
  V4l2Rig r(spec);
  Status st = r.buildAndOpen();
  ASSERT_FALSE(st.ok());
  EXPECT_THAT(st.error().message, HasSubstr("granted 1 of 16 buffers"));
}

TEST(V4l2Negotiation, MissingNodeFailsNamingIt) {
  V4l2Rig r;
  nlohmann::json p = baseParams();
  p["device"] = "/dev/v4l/by-id/usb-Nobody_Cam-video-index0";
  Status st = r.buildAndOpen(p);
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "disconnected");
  EXPECT_THAT(st.error().message,
              HasSubstr("open on /dev/v4l/by-id/usb-Nobody_Cam-video-index0 failed"));
  EXPECT_TRUE(r.backend->disconnected());
}

TEST(V4l2Params, CheckedAtConfigTimeNamingTheField) {
  V4l2Rig r;
  auto expectBad = [&](nlohmann::json p, const std::string& field, const std::string& words,
                       CameraCalibration cal = calibration()) {
    Status st = r.build(std::move(p), cal);
    ASSERT_FALSE(st.ok()) << field;
    EXPECT_EQ(st.error().code, ErrorCode::InvalidParams);
    EXPECT_EQ(st.error().field, field);
    EXPECT_THAT(st.error().message, HasSubstr(words));
  };
  nlohmann::json p = baseParams();
  p["width"] = 320;
  expectBad(p, "test: devices[0].params.width", "is 320 but the calibration says 160");
  p = baseParams();
  p["pixel_format"] = "MJPG";
  expectBad(p, "test: devices[0].params.pixel_format", "\"GREY\", \"Y16 \" or \"YUYV\"");
  p = baseParams();
  p.erase("device");
  expectBad(p, "test: devices[0].params.device", "needs params.device");
  p = baseParams();
  p["exposure"] = 5;
  expectBad(p, "test: devices[0].params.exposure", "unknown param");
  p = baseParams();
  p["buffers"] = 1;
  expectBad(p, "test: devices[0].params.buffers", "2..32");
  p = baseParams();
  p["bit_depth"] = 12;
  expectBad(p, "test: devices[0].params.bit_depth", "Y16");
  p = baseParams();
  p["capture_rule"] = "nearest";
  expectBad(p, "test: devices[0].params.capture_rule", "next_exposure");
  p = baseParams();
  p["fps"] = "fast";
  expectBad(p, "test: devices[0].params.fps", "must be a number");
}

}  // namespace
}  // namespace polarig::drivers::v4l2
