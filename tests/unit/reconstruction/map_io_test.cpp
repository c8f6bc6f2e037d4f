// The reconstruction's own file I/O (reconstruction/src/map_io.h): the PGM
// fast path decodes what OpenCV decodes, and says what is wrong with a bad
// file; the EXR writer's maps read back bit for bit through OpenCV, channels
// in the contract's order, with every codec it accepts.
#include <gtest/gtest.h>
#include <stdlib.h>

#include <cstring>
#include <fstream>
#include <random>

#include "../../../reconstruction/src/map_io.h"
#include "sphere.h"

namespace polarig::recontest {
namespace {

namespace detail = reconstruction::detail;

class MapIo : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/polarig-mapio.XXXXXX";
    dir_ = ::mkdtemp(tmpl);
  }
  void TearDown() override { fs::remove_all(dir_); }
  fs::path dir_;
};

cv::Mat randomFrame(int w, int h, int maxv, unsigned seed) {
  cv::Mat m(h, w, CV_16UC1);
  std::mt19937 rng(seed);
  for (int i = 0; i < w * h; ++i) m.at<std::uint16_t>(i) = static_cast<std::uint16_t>(rng() % (maxv + 1));
  return m;
}

TEST_F(MapIo, PgmFastPathMatchesOpenCv) {
  for (int maxv : {4095, 65535, 255}) {
    const cv::Mat m = randomFrame(37, 23, maxv, static_cast<unsigned>(maxv));
    const fs::path p = dir_ / ("f" + std::to_string(maxv) + ".pgm");
    cv::Mat written = m;
    if (maxv == 255) m.convertTo(written, CV_8U);
    ASSERT_TRUE(cv::imwrite(p.string(), written));
    bool handled = false;
    auto r = detail::readPgm(p, "f.pgm", handled);
    ASSERT_TRUE(r.ok()) << r.error().message;
    EXPECT_TRUE(handled);
    cv::Mat ocv = cv::imread(p.string(), cv::IMREAD_UNCHANGED);
    if (ocv.depth() == CV_8U) ocv.convertTo(ocv, CV_16U);
    ASSERT_EQ(r.value().type(), CV_16UC1);
    EXPECT_EQ(cv::countNonZero(r.value() != ocv), 0) << "maxval " << maxv;
  }
}

TEST_F(MapIo, PgmHeaderWithCommentsAndOtherFilesGoToOpenCv) {
  const fs::path p = dir_ / "c.pgm";
  {
    std::ofstream out(p, std::ios::binary);
    out << "P5\n# a comment\n2 1\n# another\n1000\n";
    const unsigned char px[] = {0x01, 0x02, 0x03, 0xE8};
    out.write(reinterpret_cast<const char*>(px), 4);
  }
  bool handled = false;
  auto r = detail::readPgm(p, "c.pgm", handled);
  ASSERT_TRUE(r.ok()) << r.error().message;
  EXPECT_EQ(r.value().at<std::uint16_t>(0, 0), 0x0102);
  EXPECT_EQ(r.value().at<std::uint16_t>(0, 1), 0x03E8);
  const fs::path png = dir_ / "f.png";
  ASSERT_TRUE(cv::imwrite(png.string(), randomFrame(4, 4, 4095, 1)));
  auto other = detail::readPgm(png, "f.png", handled);
  ASSERT_TRUE(other.ok());
  EXPECT_FALSE(handled);
}

TEST_F(MapIo, BadPgmIsAnErrorNamingTheFile) {
  const std::pair<const char*, const char*> cases[] = {
      {"P5\n160 120\n4095\n\x01\x02", "truncated"}, {"P5\n160\n", "malformed"}, {"P5\n0 10\n255\n", "out of range"},
      {"P5\n4 4\n70000\n", "out of range"}};
  for (const auto& [bytes, needle] : cases) {
    const fs::path p = dir_ / "bad.pgm";
    std::ofstream(p, std::ios::binary | std::ios::trunc) << bytes;
    bool handled = false;
    auto r = detail::readPgm(p, "frames/cam0/bad.pgm", handled);
    ASSERT_FALSE(r.ok()) << bytes;
    EXPECT_NE(r.error().message.find("frames/cam0/bad.pgm: cannot read image"), std::string::npos)
        << r.error().message;
    EXPECT_NE(r.error().message.find(needle), std::string::npos) << r.error().message;
  }
}

TEST_F(MapIo, ExrRoundTripsBitForBitWithEveryCodec) {
  cv::Mat n(33, 65, CV_32FC3), a(33, 65, CV_32FC1);
  cv::randn(n, 0, 1);
  cv::randu(a, 0, 1);
  n(cv::Rect(0, 0, 20, 33)).setTo(cv::Scalar::all(0));  // background, as the maps have
  for (const char* codec : {"none", "rle", "zips", "zip", "piz"}) {
    auto id = detail::exrCompressionId(codec);
    ASSERT_TRUE(id.ok());
    const fs::path pn = dir_ / (std::string("n_") + codec + ".exr"), pa = dir_ / (std::string("a_") + codec + ".exr");
    ASSERT_TRUE(detail::writeExrFloat(pn, n, id.value()).ok()) << codec;
    ASSERT_TRUE(detail::writeExrFloat(pa, a, id.value()).ok()) << codec;
    const cv::Mat rn = readExr(pn), ra = readExr(pa);
    ASSERT_EQ(rn.type(), CV_32FC3) << codec;
    ASSERT_EQ(ra.type(), CV_32FC1) << codec;
    // Same bits: compare as integers (NaN-free data, but exact either way).
    EXPECT_EQ(std::memcmp(rn.data, n.data, n.total() * n.elemSize()), 0) << codec;
    EXPECT_EQ(std::memcmp(ra.data, a.data, a.total() * a.elemSize()), 0) << codec;
  }
  EXPECT_FALSE(detail::exrCompressionId("pxr24").ok());  // lossy for float32: refused
  EXPECT_FALSE(detail::exrCompressionId("dwaa").ok());
}

TEST_F(MapIo, WriteErrorNamesThePath) {
  cv::Mat a(4, 4, CV_32FC1, cv::Scalar::all(1));
  const Status st = detail::writeExrFloat(dir_ / "no/such/dir/a.exr", a, detail::exrCompressionId("rle").value());
  ASSERT_FALSE(st.ok());
  EXPECT_NE(st.error().message.find("no/such/dir/a.exr"), std::string::npos) << st.error().message;
}

}  // namespace
}  // namespace polarig::recontest
