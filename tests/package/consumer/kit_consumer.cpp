// Links the installed driver kit: a two-buffer pool refuses a third buffer
// and counts it, as a camera back end relies on.
#include <cstdio>

#include "polarig/drivers/buffer_pool.h"

int main() {
  auto pool = polarig::drivers::BufferPool::create(2, 4096);
  auto a = pool->tryAcquire();
  auto b = pool->tryAcquire();
  auto c = pool->tryAcquire();
  if (!a || !b || c || pool->exhausted() != 1) {
    std::fprintf(stderr, "kit_consumer: the pool did not behave\n");
    return 1;
  }
  std::printf("kit_consumer: pool of %zu, %llu exhausted\n", pool->capacity(),
              static_cast<unsigned long long>(pool->exhausted()));
  return 0;
}
