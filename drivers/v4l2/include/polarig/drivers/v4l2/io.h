// The seam between the V4L2 back end and the kernel: the handful of system
// calls a V4L2 capture client makes, as a small interface, so unit tests can
// put a mocked UVC camera behind it (polarig_v4l2_mock). Every call follows
// the system call's convention: -1 (or MAP_FAILED) with errno set on failure.
// Thread-safety: thread-safe (the system implementation is stateless; mocks
// must be too: the acquisition thread and control calls use it at once).
#pragma once

#include <poll.h>
#include <sys/types.h>

#include <cstddef>
#include <memory>
#include <string>
#include <vector>

namespace polarig::drivers::v4l2 {

class V4l2Io {
 public:
  virtual ~V4l2Io() = default;
  virtual int open(const std::string& path, int flags) = 0;
  virtual int close(int fd) = 0;
  // Retries EINTR itself; other errors are returned as they are.
  virtual int ioctl(int fd, unsigned long request, void* arg) = 0;
  virtual void* mmap(std::size_t length, int prot, int flags, int fd, off_t offset) = 0;
  virtual int munmap(void* addr, std::size_t length) = 0;
  virtual int poll(struct pollfd* fds, nfds_t nfds, int timeout_ms) = 0;
  // The capture device nodes present: /dev/video* (sorted by number).
  virtual std::vector<std::string> listDevices() = 0;
  // Stable names (/dev/v4l/by-id/*, by-path/*) that resolve to `device`.
  virtual std::vector<std::string> aliases(const std::string& device) {
    (void)device;
    return {};
  }
  // The device node `path` resolves to (follows by-id symlinks).
  virtual std::string resolve(const std::string& path) { return path; }
};

// The real kernel: ::open, ::ioctl, ::mmap, ... on /dev/video*.
std::shared_ptr<V4l2Io> systemV4l2Io();

// "GREY" for V4L2_PIX_FMT_GREY; non-printable bytes as '?'.
std::string fourccToString(unsigned int fourcc);
// Exactly four characters ("Y16 " with its space); 0 if not four.
unsigned int fourccFromString(const std::string& s);

}  // namespace polarig::drivers::v4l2
