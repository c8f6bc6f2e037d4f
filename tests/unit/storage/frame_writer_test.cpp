#include "polarig/storage/frame_writer.h"

#include <condition_variable>
#include <mutex>
#include <vector>

#include <gtest/gtest.h>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "polarig/common/files.h"
#include "storage_test_util.h"

namespace polarig::storage {
namespace {

namespace fs = std::filesystem;

using test::makeFrame;
using test::ScratchDir;

// Checks that `path` reads back with OpenCV as 16-bit mono holding exactly
// the pixels makeFrame wrote.
void expectPixels(const fs::path& path, int w, int h, int bit_depth, int seed) {
  const cv::Mat m = cv::imread(path.string(), cv::IMREAD_UNCHANGED);
  ASSERT_FALSE(m.empty()) << path;
  ASSERT_EQ(m.type(), CV_16UC1) << path;
  ASSERT_EQ(m.cols, w);
  ASSERT_EQ(m.rows, h);
  std::size_t mismatches = 0;
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      const std::size_t i = static_cast<std::size_t>(y) * static_cast<std::size_t>(w) +
                            static_cast<std::size_t>(x);
      if (m.at<std::uint16_t>(y, x) != test::fakePixel(i, seed, bit_depth)) ++mismatches;
    }
  }
  EXPECT_EQ(mismatches, 0u) << path;
}

TEST(FrameFormat, ParsesNamesAndExtensions) {
  EXPECT_EQ(parseFrameFormat("pgm").value(), FrameFormat::Pgm);
  EXPECT_EQ(parseFrameFormat("png").value(), FrameFormat::Png);
  EXPECT_EQ(parseFrameFormat("tiff").value(), FrameFormat::Tiff);
  auto bad = parseFrameFormat("jpeg");
  ASSERT_FALSE(bad);
  EXPECT_EQ(bad.error().code, ErrorCode::InvalidParams);
  EXPECT_NE(bad.error().message.find("jpeg"), std::string::npos);
  EXPECT_EQ(extension(FrameFormat::Pgm), "pgm");
  EXPECT_EQ(extension(FrameFormat::Png), "png");
  EXPECT_EQ(extension(FrameFormat::Tiff), "tiff");
}

TEST(EncodeFrame, PgmIsP5BigEndianWithMaxvalFromBitDepth) {
  auto pool = drivers::BufferPool::create(1, 4 * 3 * 2);
  drivers::Frame f = makeFrame(pool, "cam0", 4, 3, 12, 7);
  auto bytes = encodeFrame(f, FrameFormat::Pgm);
  ASSERT_TRUE(bytes);
  const std::string header = "P5\n4 3\n4095\n";
  ASSERT_EQ(bytes->size(), header.size() + 4 * 3 * 2);
  EXPECT_EQ(bytes->substr(0, header.size()), header);
  for (std::size_t i = 0; i < 12; ++i) {
    const auto hi = static_cast<unsigned char>((*bytes)[header.size() + 2 * i]);
    const auto lo = static_cast<unsigned char>((*bytes)[header.size() + 2 * i + 1]);
    EXPECT_EQ((hi << 8) | lo, test::fakePixel(i, 7, 12)) << i;
  }
  // The public encoder leaves the frame as it was (host order).
  std::uint16_t first;
  std::memcpy(&first, f.pixels.data(), 2);
  EXPECT_EQ(first, test::fakePixel(0, 7, 12));
}

TEST(EncodeFrame, RejectsFrameSmallerThanItsSize) {
  auto pool = drivers::BufferPool::create(1, 16);
  drivers::Frame f = makeFrame(pool, "cam0", 2, 2, 12, 1);
  f.width = 100;  // claims more pixels than the buffer holds
  auto bytes = encodeFrame(f, FrameFormat::Png);
  ASSERT_FALSE(bytes);
  EXPECT_EQ(bytes.error().reason, "bad_frame");
}

class RoundTrip : public ::testing::TestWithParam<std::tuple<FrameFormat, int>> {};

// Every format reads back through cv::imread(IMREAD_UNCHANGED) to the same
// uint16 values, for 12-bit and full 16-bit sensors; the file is renamed into
// place (no temporary left) and its size is what Done reports.
TEST_P(RoundTrip, ImreadReadsBackTheSameValues) {
  const auto [format, bit_depth] = GetParam();
  ScratchDir dir;
  const int w = 37, h = 21;  // odd sizes catch stride mistakes
  auto pool = drivers::BufferPool::create(2, static_cast<std::size_t>(w * h * 2));
  std::vector<WrittenFrame> done;
  std::mutex m;
  const fs::path path = dir.path() / ("frame." + extension(format));
  {
    FrameWriter writer({format, 2, true, {}});
    writer.write(makeFrame(pool, "cam0", w, h, bit_depth, 3), path, [&](WrittenFrame wf) {
      std::lock_guard<std::mutex> g(m);
      done.push_back(std::move(wf));
    });
    writer.drain();
    EXPECT_EQ(writer.framesWritten(), 1u);
    EXPECT_EQ(writer.writeErrors(), 0u);
  }
  ASSERT_EQ(done.size(), 1u);
  ASSERT_FALSE(done[0].error) << done[0].error->message;
  EXPECT_EQ(done[0].path, path);
  EXPECT_EQ(done[0].bytes, fs::file_size(path));
  EXPECT_EQ(test::filesUnder(dir.path()), std::set<std::string>{path.filename().string()});
  expectPixels(path, w, h, bit_depth, 3);
  EXPECT_EQ(pool->inUse(), 0u);

  // encodeFrame produces the same file contents as the writer.
  auto again = makeFrame(pool, "cam0", w, h, bit_depth, 3);
  auto bytes = encodeFrame(again, format);
  ASSERT_TRUE(bytes);
  auto on_disk = readFile(path);
  ASSERT_TRUE(on_disk);
  EXPECT_EQ(*bytes, *on_disk);
}

INSTANTIATE_TEST_SUITE_P(Formats, RoundTrip,
                         ::testing::Combine(::testing::Values(FrameFormat::Pgm, FrameFormat::Png,
                                                              FrameFormat::Tiff),
                                            ::testing::Values(12, 16)),
                         [](const auto& param_info) {
                           return extension(std::get<0>(param_info.param)) + "_" +
                                  std::to_string(std::get<1>(param_info.param)) + "bit";
                         });

TEST(FrameWriter, ReleasesThePoolBufferBeforeDone) {
  ScratchDir dir;
  auto pool = drivers::BufferPool::create(1, 8 * 8 * 2);
  std::size_t in_use_at_done = 99;
  FrameWriter writer({FrameFormat::Pgm, 1, false, {}});
  writer.write(makeFrame(pool, "cam0", 8, 8, 12, 1), dir.path() / "a.pgm",
               [&](WrittenFrame) { in_use_at_done = pool->inUse(); });
  writer.drain();
  EXPECT_EQ(in_use_at_done, 0u);
}

TEST(FrameWriter, DrainWaitsForAllAndCountsThem) {
  ScratchDir dir;
  constexpr int kFrames = 24;
  auto pool = drivers::BufferPool::create(kFrames, 64 * 48 * 2);
  std::atomic<int> done{0};
  std::atomic<std::uint64_t> bytes{0};
  FrameWriter writer({FrameFormat::Pgm, 3, false, {}});
  for (int i = 0; i < kFrames; ++i) {
    writer.write(makeFrame(pool, "cam0", 64, 48, 12, i),
                 dir.path() / ("f" + std::to_string(i) + ".pgm"), [&](WrittenFrame wf) {
                   EXPECT_FALSE(wf.error);
                   bytes += wf.bytes;
                   ++done;
                 });
  }
  EXPECT_GE(writer.peakQueued(), 1u);
  writer.drain();
  EXPECT_EQ(done.load(), kFrames);
  EXPECT_EQ(writer.framesWritten(), static_cast<std::uint64_t>(kFrames));
  EXPECT_EQ(writer.bytesWritten(), bytes.load());
  EXPECT_EQ(writer.queued(), 0u);
  EXPECT_EQ(pool->inUse(), 0u);
  EXPECT_LE(writer.peakQueued(), static_cast<std::size_t>(kFrames));
  EXPECT_EQ(test::filesUnder(dir.path()).size(), static_cast<std::size_t>(kFrames));
}

TEST(FrameWriter, WriteErrorIsReportedNamingThePath) {
  ScratchDir dir;
  auto pool = drivers::BufferPool::create(1, 8 * 8 * 2);
  const fs::path path = dir.path() / "missing-dir" / "a.pgm";
  std::optional<Error> error;
  FrameWriter writer({FrameFormat::Pgm, 1, true, {}});
  writer.write(makeFrame(pool, "cam0", 8, 8, 12, 1), path, [&](WrittenFrame wf) { error = wf.error; });
  writer.drain();
  ASSERT_TRUE(error);
  EXPECT_EQ(error->code, ErrorCode::Storage);
  EXPECT_EQ(error->reason, "io_error");
  EXPECT_NE(error->message.find("missing-dir"), std::string::npos) << error->message;
  EXPECT_EQ(writer.writeErrors(), 1u);
  EXPECT_EQ(writer.framesWritten(), 0u);
  EXPECT_EQ(pool->inUse(), 0u);
  EXPECT_FALSE(test::anyTempFile(dir.path()));
}

TEST(FrameWriter, DestructorDrainsEverythingAccepted) {
  ScratchDir dir;
  constexpr int kFrames = 10;
  auto pool = drivers::BufferPool::create(kFrames, 32 * 32 * 2);
  std::atomic<int> done{0};
  {
    FrameWriter writer({FrameFormat::Png, 2, false, {}});
    for (int i = 0; i < kFrames; ++i) {
      writer.write(makeFrame(pool, "cam0", 32, 32, 12, i),
                   dir.path() / ("f" + std::to_string(i) + ".png"), [&](WrittenFrame) { ++done; });
    }
  }
  EXPECT_EQ(done.load(), kFrames);
  EXPECT_EQ(test::filesUnder(dir.path()).size(), static_cast<std::size_t>(kFrames));
}

TEST(FrameWriter, ExceptionInDoneDoesNotKillTheWriter) {
  ScratchDir dir;
  auto pool = drivers::BufferPool::create(2, 8 * 8 * 2);
  std::atomic<int> done{0};
  FrameWriter writer({FrameFormat::Pgm, 1, false, {}});
  writer.write(makeFrame(pool, "cam0", 8, 8, 12, 1), dir.path() / "a.pgm",
               [](WrittenFrame) { throw std::runtime_error("boom"); });
  writer.write(makeFrame(pool, "cam0", 8, 8, 12, 2), dir.path() / "b.pgm",
               [&](WrittenFrame) { ++done; });
  writer.drain();
  EXPECT_EQ(done.load(), 1);
  EXPECT_EQ(writer.framesWritten(), 2u);
}

}  // namespace
}  // namespace polarig::storage
