#include "polarig/storage/frame_writer.h"

#include <algorithm>
#include <bit>
#include <cstring>
#include <string_view>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <spdlog/spdlog.h>

#include "polarig/common/files.h"

namespace polarig::storage {

namespace {

// libtiff's COMPRESSION_NONE: frames are large and written at the cameras'
// rate, so TIFF trades size for speed (PNG is the compressed choice).
constexpr int kTiffCompressionNone = 1;
// zlib's fastest level: PNG at level 6+ cannot keep up with four 12 MP cameras.
constexpr int kPngCompression = 1;

int maxvalFor(int bit_depth) {
  if (bit_depth < 1 || bit_depth > 16) return 65535;
  return (1 << bit_depth) - 1;
}

std::string pgmHeader(const drivers::Frame& f) {
  return "P5\n" + std::to_string(f.width) + " " + std::to_string(f.height) + "\n" +
         std::to_string(maxvalFor(f.bit_depth)) + "\n";
}

std::size_t pixelCount(const drivers::Frame& f) {
  return static_cast<std::size_t>(f.width) * static_cast<std::size_t>(f.height);
}

Status checkFrame(const drivers::Frame& f) {
  if (f.width <= 0 || f.height <= 0 || !f.pixels || f.pixels.size() < pixelCount(f) * 2) {
    return makeError(ErrorCode::Internal, "bad_frame",
                     "frame " + std::to_string(f.sequence) + " of camera " + f.camera + " has " +
                         std::to_string(f.pixels.size()) + " bytes for " + std::to_string(f.width) +
                         "x" + std::to_string(f.height) + " 16-bit pixels");
  }
  return {};
}

// PGM stores 16-bit samples big-endian; the frame holds host order.
void toBigEndian16(const std::uint8_t* src, std::uint8_t* dst, std::size_t count) {
  if constexpr (std::endian::native == std::endian::big) {
    if (src != dst) std::memcpy(dst, src, count * 2);
  } else {
    // Written so GCC vectorises it; in place (src == dst) is fine.
    for (std::size_t i = 0; i < count; ++i) {
      const std::uint8_t lo = src[2 * i];
      const std::uint8_t hi = src[2 * i + 1];
      dst[2 * i] = hi;
      dst[2 * i + 1] = lo;
    }
  }
}

// Narrows host-order uint16 samples to bytes (PGM with maxval < 256).
void toBytes8(const std::uint8_t* src, std::uint8_t* dst, std::size_t count) {
  for (std::size_t i = 0; i < count; ++i) {
    std::uint16_t v;
    std::memcpy(&v, src + 2 * i, 2);
    dst[i] = static_cast<std::uint8_t>(v);
  }
}

Result<std::vector<uchar>> encodeWithOpenCv(const drivers::Frame& f, FrameFormat format) {
  // Wraps the pool buffer without copying; imencode only reads it.
  const cv::Mat mat(f.height, f.width, CV_16UC1,
                    const_cast<std::uint8_t*>(f.pixels.data()));  // NOLINT: read-only use
  std::vector<int> params;
  const char* ext = ".png";
  if (format == FrameFormat::Png) {
    params = {cv::IMWRITE_PNG_COMPRESSION, kPngCompression};
  } else {
    ext = ".tiff";
    params = {cv::IMWRITE_TIFF_COMPRESSION, kTiffCompressionNone};
  }
  std::vector<uchar> out;
  try {
    if (!cv::imencode(ext, mat, out, params)) {
      return makeError(ErrorCode::Internal, "encode_failed",
                       std::string("OpenCV could not encode a ") + (ext + 1) + " frame of camera " +
                           f.camera);
    }
  } catch (const cv::Exception& e) {
    return makeError(ErrorCode::Internal, "encode_failed",
                     std::string("OpenCV could not encode a ") + (ext + 1) + " frame of camera " +
                         f.camera + ": " + e.what());
  }
  return out;
}

}  // namespace

Result<FrameFormat> parseFrameFormat(const std::string& s) {
  if (s == "pgm") return FrameFormat::Pgm;
  if (s == "png") return FrameFormat::Png;
  if (s == "tiff" || s == "tif") return FrameFormat::Tiff;
  return paramError("frame_format", "invalid",
                    "unknown frame format \"" + s + "\" (use pgm, png or tiff)");
}

std::string extension(FrameFormat f) {
  switch (f) {
    case FrameFormat::Pgm: return "pgm";
    case FrameFormat::Png: return "png";
    case FrameFormat::Tiff: return "tiff";
  }
  return "pgm";
}

Result<std::string> encodeFrame(const drivers::Frame& frame, FrameFormat format) {
  if (Status st = checkFrame(frame); !st) return std::move(st).error();
  const std::size_t n = pixelCount(frame);
  if (format == FrameFormat::Pgm) {
    const std::string header = pgmHeader(frame);
    const bool wide = maxvalFor(frame.bit_depth) > 255;
    std::string out(header.size() + n * (wide ? 2 : 1), '\0');
    std::memcpy(out.data(), header.data(), header.size());
    auto* dst = reinterpret_cast<std::uint8_t*>(out.data() + header.size());
    if (wide) {
      toBigEndian16(frame.pixels.data(), dst, n);
    } else {
      toBytes8(frame.pixels.data(), dst, n);
    }
    return out;
  }
  auto encoded = encodeWithOpenCv(frame, format);
  if (!encoded) return std::move(encoded).error();
  return std::string(encoded->begin(), encoded->end());
}

FrameWriter::FrameWriter(Options options) : options_(std::move(options)) {
  const int n = std::max(1, options_.threads);
  threads_.reserve(static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i) threads_.emplace_back([this] { run(); });
}

FrameWriter::~FrameWriter() {
  {
    std::lock_guard<std::mutex> g(mutex_);
    stopping_ = true;
  }
  cv_.notify_all();
  // Workers leave only once the queue is empty, so this drains.
  for (auto& t : threads_) t.join();
}

void FrameWriter::write(drivers::Frame&& frame, std::filesystem::path path, Done done) {
  {
    std::lock_guard<std::mutex> g(mutex_);
    jobs_.push_back(Job{std::move(frame), std::move(path), std::move(done)});
    peak_ = std::max(peak_, jobs_.size() + active_);
  }
  cv_.notify_one();
}

void FrameWriter::drain() {
  std::unique_lock<std::mutex> lk(mutex_);
  idle_cv_.wait(lk, [this] { return jobs_.empty() && active_ == 0; });
}

std::size_t FrameWriter::queued() const {
  std::lock_guard<std::mutex> g(mutex_);
  return jobs_.size() + active_;
}

std::size_t FrameWriter::peakQueued() const {
  std::lock_guard<std::mutex> g(mutex_);
  return peak_;
}

void FrameWriter::run() {
  for (;;) {
    Job job;
    {
      std::unique_lock<std::mutex> lk(mutex_);
      cv_.wait(lk, [this] { return stopping_ || !jobs_.empty(); });
      if (jobs_.empty()) return;  // stopping and drained
      job = std::move(jobs_.front());
      jobs_.pop_front();
      ++active_;
    }
    WrittenFrame result = writeOne(job.frame, job.path);
    // The buffer goes back to the pool before anyone is told, so a camera
    // waiting on the pool sees it as early as possible.
    job.frame = drivers::Frame{};
    if (result.error) {
      errors_.fetch_add(1);
      spdlog::error("storage: frame {} not written: {}", job.path.string(), result.error->message);
    } else {
      written_.fetch_add(1);
      bytes_.fetch_add(result.bytes);
    }
    if (job.done) {
      try {
        job.done(std::move(result));
      } catch (const std::exception& e) {
        spdlog::error("storage: completion of {} threw: {}", job.path.string(), e.what());
      } catch (...) {
        spdlog::error("storage: completion of {} threw", job.path.string());
      }
    }
    job.done = nullptr;  // release what the callback captured before counting it done
    {
      std::lock_guard<std::mutex> g(mutex_);
      --active_;
      if (jobs_.empty() && active_ == 0) idle_cv_.notify_all();
    }
  }
}

WrittenFrame FrameWriter::writeOne(drivers::Frame& frame, const std::filesystem::path& path) {
  WrittenFrame out;
  out.path = path;
  if (options_.before_write) options_.before_write(path);
  if (Status st = checkFrame(frame); !st) {
    out.error = std::move(st).error().context(path.string());
    return out;
  }
  const std::size_t n = pixelCount(frame);
  if (options_.format == FrameFormat::Pgm) {
    const std::string header = pgmHeader(frame);
    std::uint8_t* px = frame.pixels.data();
    std::size_t body_bytes = n * 2;
    if (maxvalFor(frame.bit_depth) > 255) {
      // In place: the frame is ours and its buffer is released right after
      // this write, so swapping saves a 24 MB copy per 12 MP frame.
      toBigEndian16(px, px, n);
    } else {
      toBytes8(px, px, n);  // forward narrowing never overtakes its source
      body_bytes = n;
    }
    const std::string_view body(reinterpret_cast<const char*>(px), body_bytes);
    if (Status st = writeFileAtomic2(path, header, body, options_.sync); !st) {
      out.error = std::move(st).error();
      return out;
    }
    out.bytes = header.size() + body_bytes;
    return out;
  }
  auto encoded = encodeWithOpenCv(frame, options_.format);
  if (!encoded) {
    out.error = std::move(encoded).error().context(path.string());
    return out;
  }
  const std::string_view bytes(reinterpret_cast<const char*>(encoded->data()), encoded->size());
  if (Status st = writeFileAtomic(path, bytes, options_.sync); !st) {
    out.error = std::move(st).error();
    return out;
  }
  out.bytes = bytes.size();
  return out;
}

}  // namespace polarig::storage
