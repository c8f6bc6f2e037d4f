#include "polarig/common/pi_mutex.h"

#include <cerrno>
#include <cstring>
#include <stdexcept>
#include <string>

namespace polarig {

namespace {
[[noreturn]] void fail(const char* what, int rc) {
  throw std::runtime_error(std::string("PiMutex: ") + what + ": " + std::strerror(rc));
}
}  // namespace

PiMutex::PiMutex() {
  pthread_mutexattr_t attr;
  pthread_mutexattr_init(&attr);
  // Without PI support (it needs futex PI, in every Linux since 2.6.18) the
  // lock still works, only without the priority boost.
  (void)pthread_mutexattr_setprotocol(&attr, PTHREAD_PRIO_INHERIT);
  const int rc = pthread_mutex_init(&mutex_, &attr);
  pthread_mutexattr_destroy(&attr);
  if (rc != 0) fail("init", rc);
}

PiMutex::~PiMutex() { pthread_mutex_destroy(&mutex_); }

void PiMutex::lock() {
  if (const int rc = pthread_mutex_lock(&mutex_); rc != 0) fail("lock", rc);
}

void PiMutex::unlock() { pthread_mutex_unlock(&mutex_); }

bool PiMutex::try_lock() {
  const int rc = pthread_mutex_trylock(&mutex_);
  if (rc == 0) return true;
  if (rc == EBUSY) return false;
  fail("trylock", rc);
}

}  // namespace polarig
