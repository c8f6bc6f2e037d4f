// A fixed pool of equally sized frame buffers. Cameras take a buffer before a
// frame is read out and hand it on inside the Frame; the buffer returns to the
// pool when the last owner (normally the storage writer) lets go. Nothing is
// allocated after construction, so peak frame memory is bounded by the pool.
// The buffers are faulted in and locked in RAM at construction (mlock, best
// effort: RLIMIT_MEMLOCK may refuse it, then they are only faulted in), so a
// camera filling one mid-take never waits for the kernel to find a page.
// Thread-safety: thread-safe.
#pragma once

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <mutex>
#include <vector>

#include "polarig/common/pi_mutex.h"

namespace polarig::drivers {

class BufferPool;

// Move-only handle on one pool buffer; returns it to the pool on destruction.
class PooledBuffer {
 public:
  PooledBuffer() = default;
  PooledBuffer(PooledBuffer&& o) noexcept;
  PooledBuffer& operator=(PooledBuffer&& o) noexcept;
  PooledBuffer(const PooledBuffer&) = delete;
  PooledBuffer& operator=(const PooledBuffer&) = delete;
  ~PooledBuffer();

  std::uint8_t* data() { return data_; }
  const std::uint8_t* data() const { return data_; }
  std::size_t size() const { return size_; }
  explicit operator bool() const { return data_ != nullptr; }
  void reset();

 private:
  friend class BufferPool;
  PooledBuffer(std::shared_ptr<BufferPool> pool, std::uint8_t* data, std::size_t size)
      : pool_(std::move(pool)), data_(data), size_(size) {}
  std::shared_ptr<BufferPool> pool_;
  std::uint8_t* data_ = nullptr;
  std::size_t size_ = 0;
};

class BufferPool : public std::enable_shared_from_this<BufferPool> {
 public:
  static std::shared_ptr<BufferPool> create(std::size_t count, std::size_t buffer_bytes);

  // Never blocks: an empty optional-like (false) handle when all are in use;
  // the caller counts that as a dropped frame.
  PooledBuffer tryAcquire();

  std::size_t capacity() const { return count_; }
  std::size_t bufferBytes() const { return buffer_bytes_; }
  std::size_t inUse() const;
  std::size_t peakInUse() const;
  std::uint64_t exhausted() const { return exhausted_.load(); }
  // Whether mlock() held the buffers in RAM (false: RLIMIT_MEMLOCK refused).
  bool locked() const { return locked_; }
  ~BufferPool();

 private:
  friend class PooledBuffer;
  BufferPool(std::size_t count, std::size_t buffer_bytes);
  void release(std::uint8_t* data);

  std::size_t count_;
  std::size_t buffer_bytes_;
  std::unique_ptr<std::uint8_t[]> storage_;
  bool locked_ = false;
  // Camera threads (some real-time) acquire, storage writers release.
  mutable PiMutex mutex_;
  std::vector<std::uint8_t*> free_;
  std::size_t peak_ = 0;
  std::atomic<std::uint64_t> exhausted_{0};
};

}  // namespace polarig::drivers
