// Helpers for the storage tests: frames from a real BufferPool with fake
// pixels, scratch directories, file listings. Thread-safety: thread-bound.
#pragma once

#include <unistd.h>

#include <atomic>
#include <cstring>
#include <filesystem>
#include <memory>
#include <set>
#include <string>

#include <gtest/gtest.h>

#include "polarig/drivers/buffer_pool.h"
#include "polarig/drivers/camera.h"

namespace polarig::storage::test {

namespace fs = std::filesystem;

// Value of pixel i of a frame made with `seed`, kept within `bit_depth` bits.
inline std::uint16_t fakePixel(std::size_t i, int seed, int bit_depth) {
  const std::uint32_t v = static_cast<std::uint32_t>(i * 2654435761u + static_cast<std::uint32_t>(seed) * 40503u);
  const std::uint32_t mask = bit_depth >= 16 ? 0xffffu : ((1u << bit_depth) - 1u);
  return static_cast<std::uint16_t>((v ^ (v >> 13)) & mask);
}

// A frame holding a buffer from `pool`; pixels from fakePixel. Fails the test
// (and returns an empty frame) when the pool is exhausted.
inline drivers::Frame makeFrame(const std::shared_ptr<drivers::BufferPool>& pool,
                                const std::string& camera, int width, int height, int bit_depth,
                                int seed, std::uint64_t sequence = 0) {
  drivers::Frame f;
  f.camera = camera;
  f.sequence = sequence;
  f.timestamp_ns = 1000 + static_cast<TimeNs>(seed);
  f.width = width;
  f.height = height;
  f.bit_depth = bit_depth;
  f.pixels = pool->tryAcquire();
  EXPECT_TRUE(static_cast<bool>(f.pixels)) << "pool exhausted";
  if (!f.pixels) return f;
  auto* p = f.pixels.data();
  const std::size_t n = static_cast<std::size_t>(width) * static_cast<std::size_t>(height);
  for (std::size_t i = 0; i < n; ++i) {
    const std::uint16_t v = fakePixel(i, seed, bit_depth);
    std::memcpy(p + 2 * i, &v, 2);
  }
  return f;
}

// A fresh directory under the system temp dir, removed at the end.
class ScratchDir {
 public:
  ScratchDir() {
    static std::atomic<int> counter{0};
    path_ = fs::temp_directory_path() /
            ("polarig-storage-test-" + std::to_string(::getpid()) + "-" + std::to_string(counter++));
    fs::remove_all(path_);
    fs::create_directories(path_);
  }
  ~ScratchDir() {
    std::error_code ec;
    fs::remove_all(path_, ec);
  }
  const fs::path& path() const { return path_; }

 private:
  fs::path path_;
};

// Every regular file under `dir`, relative, generic separators.
inline std::set<std::string> filesUnder(const fs::path& dir) {
  std::set<std::string> out;
  std::error_code ec;
  for (fs::recursive_directory_iterator it(dir, ec), end; !ec && it != end; it.increment(ec)) {
    if (it->is_regular_file()) out.insert(it->path().lexically_relative(dir).generic_string());
  }
  return out;
}

// Every entry (file or directory) under `dir`.
inline std::size_t entriesUnder(const fs::path& dir) {
  std::size_t n = 0;
  std::error_code ec;
  for (fs::recursive_directory_iterator it(dir, ec), end; !ec && it != end; it.increment(ec)) ++n;
  return n;
}

inline bool anyTempFile(const fs::path& dir) {
  for (const auto& f : filesUnder(dir)) {
    if (f.find(".tmp.") != std::string::npos || fs::path(f).filename().string()[0] == '.') return true;
  }
  return false;
}

}  // namespace polarig::storage::test
