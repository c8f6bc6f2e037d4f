// Writes frames to disk off the sequencer thread. Frames arrive holding pool
// buffers, so the queue is bounded by the pools; writer threads encode (PGM,
// PNG or TIFF), write under a temporary name, flush and rename, then release
// the buffer and report completion. Thread-safety: thread-safe.
#pragma once

#include <atomic>
#include <condition_variable>
#include <deque>
#include <filesystem>
#include <functional>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "polarig/common/result.h"
#include "polarig/drivers/camera.h"

namespace polarig::storage {

enum class FrameFormat { Pgm, Png, Tiff };
Result<FrameFormat> parseFrameFormat(const std::string& s);
std::string extension(FrameFormat f);  // "pgm", "png", "tiff"

struct WrittenFrame {
  std::filesystem::path path;
  std::uint64_t bytes = 0;
  std::optional<Error> error;
};

// Encodes a frame into the bytes of its file (exposed for tests and tools).
Result<std::string> encodeFrame(const drivers::Frame& frame, FrameFormat format);

class FrameWriter {
 public:
  struct Options {
    FrameFormat format = FrameFormat::Pgm;
    int threads = 2;
    bool sync = true;  // fdatasync each frame before rename
  };
  explicit FrameWriter(Options options);
  ~FrameWriter();  // drains the queue: nothing accepted is lost

  using Done = std::function<void(WrittenFrame)>;
  // Never blocks. `path` is the final path (extension added by the caller).
  void write(drivers::Frame&& frame, std::filesystem::path path, Done done);
  // Waits until every frame accepted so far is on disk.
  void drain();

  std::uint64_t framesWritten() const { return written_.load(); }
  std::uint64_t bytesWritten() const { return bytes_.load(); }
  std::uint64_t writeErrors() const { return errors_.load(); }
  std::size_t queued() const;
  const Options& options() const { return options_; }

 private:
  struct Job {
    drivers::Frame frame;
    std::filesystem::path path;
    Done done;
  };
  void run();

  Options options_;
  mutable std::mutex mutex_;
  std::condition_variable cv_;
  std::condition_variable idle_cv_;
  std::deque<Job> jobs_;
  std::size_t active_ = 0;
  bool stopping_ = false;
  std::atomic<std::uint64_t> written_{0}, bytes_{0}, errors_{0};
  std::vector<std::thread> threads_;
};

}  // namespace polarig::storage
