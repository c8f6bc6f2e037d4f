#include "polarig/drivers/buffer_pool.h"

#include <sys/mman.h>

#include <algorithm>
#include <cstring>

namespace polarig::drivers {

PooledBuffer::PooledBuffer(PooledBuffer&& o) noexcept
    : pool_(std::move(o.pool_)), data_(o.data_), size_(o.size_) {
  o.data_ = nullptr;
  o.size_ = 0;
}

PooledBuffer& PooledBuffer::operator=(PooledBuffer&& o) noexcept {
  if (this != &o) {
    reset();
    pool_ = std::move(o.pool_);
    data_ = o.data_;
    size_ = o.size_;
    o.data_ = nullptr;
    o.size_ = 0;
  }
  return *this;
}

PooledBuffer::~PooledBuffer() { reset(); }

void PooledBuffer::reset() {
  if (data_ && pool_) pool_->release(data_);
  data_ = nullptr;
  size_ = 0;
  pool_.reset();
}

std::shared_ptr<BufferPool> BufferPool::create(std::size_t count, std::size_t buffer_bytes) {
  return std::shared_ptr<BufferPool>(new BufferPool(count, buffer_bytes));
}

BufferPool::BufferPool(std::size_t count, std::size_t buffer_bytes)
    : count_(count), buffer_bytes_(buffer_bytes), storage_(new std::uint8_t[count * buffer_bytes]) {
  // mlock also faults every page in; without it, touch each page ourselves.
  const std::size_t bytes = count * buffer_bytes;
  locked_ = bytes > 0 && ::mlock(storage_.get(), bytes) == 0;
  if (!locked_) std::memset(storage_.get(), 0, bytes);
  free_.reserve(count);
  for (std::size_t i = 0; i < count; ++i) free_.push_back(storage_.get() + i * buffer_bytes);
}

BufferPool::~BufferPool() {
  // Heap memory may stay mapped after delete: unlock it explicitly.
  if (locked_) ::munlock(storage_.get(), count_ * buffer_bytes_);
}

PooledBuffer BufferPool::tryAcquire() {
  std::lock_guard<PiMutex> g(mutex_);
  if (free_.empty()) {
    exhausted_.fetch_add(1);
    return {};
  }
  std::uint8_t* p = free_.back();
  free_.pop_back();
  peak_ = std::max(peak_, count_ - free_.size());
  return PooledBuffer(shared_from_this(), p, buffer_bytes_);
}

void BufferPool::release(std::uint8_t* data) {
  std::lock_guard<PiMutex> g(mutex_);
  free_.push_back(data);
}

std::size_t BufferPool::inUse() const {
  std::lock_guard<PiMutex> g(mutex_);
  return count_ - free_.size();
}

std::size_t BufferPool::peakInUse() const {
  std::lock_guard<PiMutex> g(mutex_);
  return peak_;
}

}  // namespace polarig::drivers
