// probeV4l2: what `polarig devices probe` lists.
#include <gtest/gtest.h>

#include "polarig/drivers/v4l2/backends.h"
#include "polarig/drivers/v4l2/mock_uvc.h"

namespace polarig::drivers::v4l2 {
namespace {

TEST(V4l2Probe, ListsEveryNodeWithCapabilitiesAndFormats) {
  mock::MockUvcIo io;
  io.addDevice("/dev/video0");
  mock::MockUvcSpec meta;
  meta.device_caps = V4L2_CAP_META_CAPTURE | V4L2_CAP_STREAMING;
  io.addDevice("/dev/video1", meta);
  const nlohmann::json j = probeV4l2(io);
  ASSERT_EQ(j.size(), 2u);
  EXPECT_EQ(j[0]["path"], "/dev/video0");
  EXPECT_EQ(j[0]["driver"], "uvcvideo");
  EXPECT_EQ(j[0]["card"], "Mock UVC Camera");
  EXPECT_EQ(j[0]["bus"], "usb-0000:00:14.0-1");
  EXPECT_EQ(j[0]["usable"], true);
  EXPECT_NE(std::find(j[0]["capabilities"].begin(), j[0]["capabilities"].end(), "streaming"),
            j[0]["capabilities"].end());
  ASSERT_EQ(j[0]["formats"].size(), 3u);
  EXPECT_EQ(j[0]["formats"][1]["fourcc"], "GREY");
  EXPECT_EQ(j[0]["formats"][2]["fourcc"], "Y16 ");
  EXPECT_EQ(j[0]["formats"][1]["sizes"][1], nlohmann::json({160, 120}));
  EXPECT_EQ(j[1]["usable"], false);
  EXPECT_TRUE(j[1]["formats"].empty());
  EXPECT_EQ(io.stats("/dev/video0").open_fds, 0);  // probe closes what it opened
}

TEST(V4l2Probe, UnpluggedNodeIsNotListed) {
  mock::MockUvcIo io;
  io.addDevice("/dev/video0");
  io.unplug("/dev/video0");
  EXPECT_TRUE(probeV4l2(io).empty());
}

TEST(V4l2Probe, RealSystemAnswersWithAList) {
  // Here there are no video devices: an empty list, not an error.
  const nlohmann::json j = probeV4l2();
  ASSERT_TRUE(j.is_array());
  for (const auto& d : j) EXPECT_TRUE(d.contains("path"));
}

TEST(V4l2Fourcc, RoundTrips) {
  EXPECT_EQ(fourccToString(V4L2_PIX_FMT_Y16), "Y16 ");
  EXPECT_EQ(fourccFromString("GREY"), static_cast<unsigned>(V4L2_PIX_FMT_GREY));
  EXPECT_EQ(fourccFromString("Y16"), 0u);
}

}  // namespace
}  // namespace polarig::drivers::v4l2
