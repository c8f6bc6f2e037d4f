// Writes frames to disk off the sequencer thread. Frames arrive holding pool
// buffers, so the queue is bounded by the camera buffer pools (a camera with
// no free buffer drops the frame and counts it; nothing here ever blocks the
// sequencer). Writer threads encode (PGM, PNG or TIFF), write under a
// temporary name, flush and rename, then release the buffer and report
// completion. Thread-safety: thread-safe.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <filesystem>
#include <functional>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "polarig/common/result.h"
#include "polarig/drivers/camera.h"

namespace polarig::storage {

enum class FrameFormat { Pgm, Png, Tiff };
// "pgm" | "png" | "tiff" (also "tif"); InvalidParams naming the text otherwise.
Result<FrameFormat> parseFrameFormat(const std::string& s);
std::string extension(FrameFormat f);  // "pgm", "png", "tiff"

struct WrittenFrame {
  std::filesystem::path path;  // the final path, as given to write()
  std::uint64_t bytes = 0;     // file size on disk; 0 on error
  std::optional<Error> error;  // Storage (disk_full | io_error) naming the path, or Internal
};

// Encodes a frame into the bytes of its file (exposed for tests and tools).
// PGM: P5, 16-bit big-endian samples, maxval 2^bit_depth - 1 (8-bit samples
// when bit_depth <= 8, as the PGM format requires for maxval < 256).
// PNG: 16-bit grey, zlib level 1. TIFF: 16-bit grey, uncompressed.
// FrameWriter does not call this for PGM: it swaps bytes in the frame's own
// buffer and writes header and pixels with one write() each, copying nothing.
Result<std::string> encodeFrame(const drivers::Frame& frame, FrameFormat format);

class FrameWriter {
 public:
  struct Options {
    FrameFormat format = FrameFormat::Pgm;
    int threads = 2;
    bool sync = true;  // fdatasync each frame (and its directory) before reporting it done
    // Test hook: runs on the writer thread before each frame is encoded, so a
    // test can hold one write back and see others complete first.
    std::function<void(const std::filesystem::path&)> before_write = nullptr;
  };
  explicit FrameWriter(Options options);
  ~FrameWriter();  // drains the queue: nothing accepted is lost
  FrameWriter(const FrameWriter&) = delete;
  FrameWriter& operator=(const FrameWriter&) = delete;

  // Runs on a writer thread after the file is renamed into place (or the
  // write failed) and the frame's pool buffer has been released. It must not
  // call drain() (it would wait for itself).
  using Done = std::function<void(WrittenFrame)>;
  // Never blocks. `path` is the final path (extension added by the caller);
  // its directory must exist.
  void write(drivers::Frame&& frame, std::filesystem::path path, Done done);
  // Waits until every frame accepted so far is on disk and its Done has run.
  void drain();

  std::uint64_t framesWritten() const { return written_.load(); }
  std::uint64_t bytesWritten() const { return bytes_.load(); }
  std::uint64_t writeErrors() const { return errors_.load(); }
  // Frames accepted and not yet done (waiting or being written); each holds a
  // pool buffer. peakQueued() is the most there have been at once.
  std::size_t queued() const;
  std::size_t peakQueued() const;
  const Options& options() const { return options_; }

 private:
  struct Job {
    drivers::Frame frame;
    std::filesystem::path path;
    Done done;
  };
  void run();
  WrittenFrame writeOne(drivers::Frame& frame, const std::filesystem::path& path);

  Options options_;
  mutable std::mutex mutex_;
  std::condition_variable cv_;
  std::condition_variable idle_cv_;
  std::deque<Job> jobs_;
  std::size_t active_ = 0;
  std::size_t peak_ = 0;
  bool stopping_ = false;
  std::atomic<std::uint64_t> written_{0}, bytes_{0}, errors_{0};
  std::vector<std::thread> threads_;
};

}  // namespace polarig::storage
