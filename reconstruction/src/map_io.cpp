// See map_io.h. Why not OpenCV for these: its EXR writer cannot choose the
// zlib level or the channel names and copies each map into OpenEXR's frame
// buffer line by line; its PGM reader swaps bytes sample by sample through a
// stream. Measured on a 12 MP camera in bench/recon_bench (docs/benchmarks.md).
#include "map_io.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cerrno>
#include <cstdint>
#include <cstring>
#include <exception>
#include <optional>
#include <stdexcept>
#include <utility>

#include <OpenEXR/ImfChannelList.h>
#include <OpenEXR/ImfCompression.h>
#include <OpenEXR/ImfFrameBuffer.h>
#include <OpenEXR/ImfHeader.h>
#include <OpenEXR/ImfIO.h>
#include <OpenEXR/ImfOutputFile.h>

namespace polarig::reconstruction::detail {
namespace {

namespace fs = std::filesystem;

Error ioError(const fs::path& path, const char* what, int err) {
  return makeError(ErrorCode::Storage, err == ENOSPC ? "disk_full" : "io_error",
                   std::string("cannot ") + what + " " + path.string() + ": " + std::strerror(err));
}

class Fd {
 public:
  explicit Fd(int fd) : fd_(fd) {}
  ~Fd() {
    if (fd_ >= 0) ::close(fd_);
  }
  Fd(const Fd&) = delete;
  Fd& operator=(const Fd&) = delete;
  int get() const { return fd_; }
  int release() { return std::exchange(fd_, -1); }

 private:
  int fd_;
};

Status pwriteAll(int fd, const char* p, std::size_t n, off_t at, const fs::path& path) {
  while (n > 0) {
    const ssize_t w = ::pwrite(fd, p, n, at);
    if (w < 0) {
      if (errno == EINTR) continue;
      return ioError(path, "write", errno);
    }
    p += w;
    n -= static_cast<std::size_t>(w);
    at += w;
  }
  return {};
}

// An OpenEXR output stream on a file descriptor: buffered, and every
// kWritebackBytes it asks the kernel to start writing back what it has
// written (sync_file_range), so the final fdatasync waits for the last few
// megabytes instead of the whole file. OpenEXR seeks back once, to fill in
// the line offset table.
class SyncedStream : public Imf::OStream {
 public:
  SyncedStream(int fd, const fs::path& path) : Imf::OStream(path.c_str()), fd_(fd), path_(path) {
    buf_.reserve(kBufferBytes);
  }
  void write(const char c[], int n) override {
    if (buf_.size() + static_cast<std::size_t>(n) > kBufferBytes) flush();
    if (static_cast<std::size_t>(n) > kBufferBytes) {
      put(c, static_cast<std::size_t>(n), pos_);
      pos_ += n;
      return;
    }
    buf_.insert(buf_.end(), c, c + n);
  }
  uint64_t tellp() override { return static_cast<uint64_t>(pos_) + buf_.size(); }
  void seekp(uint64_t p) override {
    flush();
    pos_ = static_cast<off_t>(p);
  }
  void flush() {
    if (buf_.empty()) return;
    put(buf_.data(), buf_.size(), pos_);
    pos_ += static_cast<off_t>(buf_.size());
    buf_.clear();
  }
  // The first error seen (OpenEXR is told by an exception, we by this).
  const std::optional<Error>& error() const { return error_; }

 private:
  static constexpr std::size_t kBufferBytes = 1u << 20;
  static constexpr off_t kWritebackBytes = 16 << 20;

  void put(const char* p, std::size_t n, off_t at) {
    if (Status st = pwriteAll(fd_, p, n, at, path_); !st) {
      error_ = st.error();
      throw std::runtime_error(st.error().message);
    }
    const off_t end = at + static_cast<off_t>(n);
    if (end - started_ >= kWritebackBytes) {
      // Advisory: a failure here only means the data goes out at fdatasync.
      ::sync_file_range(fd_, started_, end - started_, SYNC_FILE_RANGE_WRITE);
      started_ = end;
    }
  }

  int fd_;
  fs::path path_;
  std::vector<char> buf_;
  off_t pos_ = 0, started_ = 0;
  std::optional<Error> error_;
};

Result<int> createFile(const fs::path& path) {
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) return ioError(path, "create", errno);
  return fd;
}

}  // namespace

void adviseHugePages(const cv::Mat& m) {
  if (m.empty()) return;
  constexpr std::uintptr_t kHuge = 2u << 20;
  const auto begin = reinterpret_cast<std::uintptr_t>(m.datastart);
  const auto end = reinterpret_cast<std::uintptr_t>(m.dataend);
  const std::uintptr_t a = (begin + kHuge - 1) & ~(kHuge - 1), b = end & ~(kHuge - 1);
  if (b > a) ::madvise(reinterpret_cast<void*>(a), b - a, MADV_HUGEPAGE);
}

void createHuge(cv::Mat& m, int rows, int cols, int type) {
  if (m.rows == rows && m.cols == cols && m.type() == type) return;
  m.create(rows, cols, type);
  adviseHugePages(m);
}

Result<int> exrCompressionId(const std::string& name) {
  static const std::pair<const char*, Imf::Compression> kTable[] = {{"none", Imf::NO_COMPRESSION},
                                                                    {"rle", Imf::RLE_COMPRESSION},
                                                                    {"zips", Imf::ZIPS_COMPRESSION},
                                                                    {"zip", Imf::ZIP_COMPRESSION},
                                                                    {"piz", Imf::PIZ_COMPRESSION}};
  for (const auto& [n, v] : kTable)
    if (name == n) return static_cast<int>(v);
  return paramError("exr_compression", "bad_value",
                    "exr_compression \"" + name + "\" is not one of none, rle, zips, zip, piz (lossless codecs)");
}

Status writeExrFloat(const fs::path& path, const cv::Mat& map, int compression) {
  if (map.depth() != CV_32F || (map.channels() != 1 && map.channels() != 3) || !map.isContinuous())
    return makeError(ErrorCode::Internal, "encode_failed", path.filename().string() + ": not a float map");
  auto created = createFile(path);
  if (!created) return std::move(created).error();
  Fd fd(created.value());
  SyncedStream out(fd.get(), path);
  try {
    Imf::Header header(map.cols, map.rows);
    header.compression() = static_cast<Imf::Compression>(compression);
    const std::size_t px = 4 * static_cast<std::size_t>(map.channels());
    const std::size_t row = px * static_cast<std::size_t>(map.cols);
    char* base = const_cast<char*>(reinterpret_cast<const char*>(map.data));  // NOLINT: OpenEXR only reads
    Imf::FrameBuffer fb;
    if (map.channels() == 1) {
      header.channels().insert("Y", Imf::Channel(Imf::FLOAT));
      fb.insert("Y", Imf::Slice(Imf::FLOAT, base, px, row));
    } else {
      const std::pair<const char*, int> channels[] = {{"R", 2}, {"G", 1}, {"B", 0}};
      for (const auto& [name, c] : channels) {
        header.channels().insert(name, Imf::Channel(Imf::FLOAT));
        fb.insert(name, Imf::Slice(Imf::FLOAT, base + 4 * c, px, row));
      }
    }
    {
      // numThreads 0: OpenEXR's thread pool is process-wide and its threads
      // keep the scheduling class of whoever first made them (the daemon's
      // worker is SCHED_IDLE); the caller writes the maps of a camera on its
      // own threads, one file each, which keeps both cores busy.
      Imf::OutputFile file(out, header, 0);
      file.setFrameBuffer(fb);
      file.writePixels(map.rows);
    }
    out.flush();
  } catch (const std::exception& e) {
    if (out.error()) return *out.error();
    return makeError(ErrorCode::Storage, "encode_failed", path.filename().string() + ": cannot encode: " + e.what());
  }
  if (::fdatasync(fd.get()) != 0) return ioError(path, "flush", errno);
  if (::close(fd.release()) != 0) return ioError(path, "close", errno);
  return {};
}

Status writeSynced(const fs::path& path, std::string_view bytes) {
  auto created = createFile(path);
  if (!created) return std::move(created).error();
  Fd fd(created.value());
  if (Status st = pwriteAll(fd.get(), bytes.data(), bytes.size(), 0, path); !st) return st;
  if (::fdatasync(fd.get()) != 0) return ioError(path, "flush", errno);
  if (::close(fd.release()) != 0) return ioError(path, "close", errno);
  return {};
}

Result<cv::Mat> readPgm(const fs::path& path, const std::string& label, bool& handled) {
  handled = false;
  const int raw_fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (raw_fd < 0) return ioError(path, "open", errno);
  Fd fd(raw_fd);
  char head[512];
  ssize_t got = ::pread(fd.get(), head, sizeof head, 0);
  if (got < 2 || head[0] != 'P' || head[1] != '5') return cv::Mat();  // not a binary PGM: OpenCV's turn
  handled = true;
  auto bad = [&](const std::string& why) {
    return makeError(ErrorCode::Storage, "bad_image", label + ": cannot read image: " + why);
  };
  // Header: "P5", then width, height, maxval as decimal numbers separated by
  // whitespace (comments from '#' to the end of a line), then one whitespace.
  std::size_t i = 2;
  long values[3] = {0, 0, 0};
  for (long& v : values) {
    for (;;) {
      while (i < static_cast<std::size_t>(got) && std::isspace(static_cast<unsigned char>(head[i]))) ++i;
      if (i < static_cast<std::size_t>(got) && head[i] == '#') {
        while (i < static_cast<std::size_t>(got) && head[i] != '\n') ++i;
        continue;
      }
      break;
    }
    const std::size_t start = i;
    while (i < static_cast<std::size_t>(got) && head[i] >= '0' && head[i] <= '9' && i - start < 9)
      v = v * 10 + (head[i++] - '0');
    if (i == start) return bad("malformed PGM header");
  }
  if (i >= static_cast<std::size_t>(got) || !std::isspace(static_cast<unsigned char>(head[i])))
    return bad("malformed PGM header");
  ++i;
  const long w = values[0], h = values[1], maxval = values[2];
  if (w <= 0 || h <= 0 || maxval <= 0 || maxval > 65535) return bad("PGM size or maxval out of range");
  const std::size_t bps = maxval > 255 ? 2 : 1;
  const std::size_t samples = static_cast<std::size_t>(w) * static_cast<std::size_t>(h);
  struct stat st {};
  if (::fstat(fd.get(), &st) != 0) return ioError(path, "stat", errno);
  if (static_cast<std::size_t>(st.st_size) < i + samples * bps)
    return bad("truncated PGM (" + std::to_string(st.st_size) + " bytes, " + std::to_string(i + samples * bps) +
               " expected)");
  ::posix_fadvise(fd.get(), 0, 0, POSIX_FADV_SEQUENTIAL);
  cv::Mat m;  // 24 MB at 12 MP: 12 faults in huge pages instead of 6000
  createHuge(m, static_cast<int>(h), static_cast<int>(w), CV_16UC1);
  std::vector<std::uint8_t> narrow;
  char* dst = bps == 2 ? reinterpret_cast<char*>(m.data) : nullptr;
  if (bps == 1) {
    narrow.resize(samples);
    dst = reinterpret_cast<char*>(narrow.data());
  }
  std::size_t left = samples * bps;
  off_t at = static_cast<off_t>(i);
  while (left > 0) {
    const ssize_t r = ::pread(fd.get(), dst, left, at);
    if (r < 0 && errno == EINTR) continue;
    if (r < 0) return ioError(path, "read", errno);
    if (r == 0) return bad("truncated PGM");
    dst += r;
    at += r;
    left -= static_cast<std::size_t>(r);
  }
  auto* px = reinterpret_cast<std::uint16_t*>(m.data);
  if (bps == 2) {
    // Big-endian samples (the PGM rule); a plain loop g++ vectorises.
    for (std::size_t k = 0; k < samples; ++k) px[k] = static_cast<std::uint16_t>((px[k] >> 8) | (px[k] << 8));
  } else {
    for (std::size_t k = 0; k < samples; ++k) px[k] = narrow[k];
  }
  return m;
}

}  // namespace polarig::reconstruction::detail
