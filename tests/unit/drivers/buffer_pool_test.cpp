// BufferPool: bounded, never blocking, and resident before the first frame.
#include "polarig/drivers/buffer_pool.h"

#include <sys/mman.h>
#include <sys/resource.h>
#include <unistd.h>

#include <cstdint>
#include <vector>

#include <gtest/gtest.h>

namespace polarig::drivers {
namespace {

// Pages of [p, p + n) that are not in RAM (mincore).
std::size_t pagesNotResident(const std::uint8_t* p, std::size_t n) {
  const auto page = static_cast<std::uintptr_t>(::sysconf(_SC_PAGESIZE));
  const auto start = reinterpret_cast<std::uintptr_t>(p) & ~(page - 1);
  const std::size_t len = reinterpret_cast<std::uintptr_t>(p) + n - start;
  std::vector<unsigned char> vec((len + page - 1) / page);
  if (::mincore(reinterpret_cast<void*>(start), len, vec.data()) != 0) return vec.size();
  std::size_t missing = 0;
  for (unsigned char v : vec) missing += (v & 1) ? 0 : 1;
  return missing;
}

TEST(BufferPool, EveryBufferIsResidentBeforeItsFirstUse) {
  // 64 MiB: large enough that malloc maps it fresh, untouched pages included.
  constexpr std::size_t kCount = 16, kBytes = 4u << 20;
  auto pool = BufferPool::create(kCount, kBytes);
  std::vector<PooledBuffer> held;
  for (std::size_t i = 0; i < kCount; ++i) {
    held.push_back(pool->tryAcquire());
    ASSERT_TRUE(held.back());
    EXPECT_EQ(pagesNotResident(held.back().data(), held.back().size()), 0u) << "buffer " << i;
  }
}

TEST(BufferPool, LockedWhereverTheMemlockLimitAllowsIt) {
  rlimit lim{};
  ASSERT_EQ(::getrlimit(RLIMIT_MEMLOCK, &lim), 0);
  constexpr std::size_t kCount = 4, kBytes = 1u << 20;
  auto pool = BufferPool::create(kCount, kBytes);
  if (lim.rlim_cur == RLIM_INFINITY) {
    EXPECT_TRUE(pool->locked());
  }
  // A limit below the pool's size (the unprivileged default is 8 MiB) cannot
  // lock it; what matters is that the pool still works.
  auto big = BufferPool::create(2, 64u << 20);
  if (lim.rlim_cur != RLIM_INFINITY && lim.rlim_cur < (128u << 20) && ::geteuid() != 0) {
    EXPECT_FALSE(big->locked());
  }
  PooledBuffer b = big->tryAcquire();
  ASSERT_TRUE(b);
  b.data()[0] = 1;
  b.data()[b.size() - 1] = 2;
}

TEST(BufferPool, AnEmptyPoolIsCountedNotWaitedFor) {
  auto pool = BufferPool::create(2, 64);
  PooledBuffer a = pool->tryAcquire(), b = pool->tryAcquire();
  ASSERT_TRUE(a && b);
  EXPECT_FALSE(pool->tryAcquire());
  EXPECT_EQ(pool->exhausted(), 1u);
  a.reset();
  EXPECT_TRUE(pool->tryAcquire());
  EXPECT_EQ(pool->peakInUse(), 2u);
}

}  // namespace
}  // namespace polarig::drivers
