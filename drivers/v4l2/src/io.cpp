// The real kernel behind the V4L2 seam.
#include "polarig/drivers/v4l2/io.h"

#include <fcntl.h>
#include <sys/ioctl.h>
#include <sys/mman.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstdlib>
#include <filesystem>
#include <system_error>

namespace polarig::drivers::v4l2 {
namespace {

namespace fs = std::filesystem;

class SystemIo final : public V4l2Io {
 public:
  int open(const std::string& path, int flags) override {
    return ::open(path.c_str(), flags | O_CLOEXEC);
  }
  int close(int fd) override { return ::close(fd); }
  int ioctl(int fd, unsigned long request, void* arg) override {
    int r = 0;
    do {
      r = ::ioctl(fd, request, arg);
    } while (r == -1 && errno == EINTR);
    return r;
  }
  void* mmap(std::size_t length, int prot, int flags, int fd, off_t offset) override {
    return ::mmap(nullptr, length, prot, flags, fd, offset);
  }
  int munmap(void* addr, std::size_t length) override { return ::munmap(addr, length); }
  int poll(struct pollfd* fds, nfds_t nfds, int timeout_ms) override {
    return ::poll(fds, nfds, timeout_ms);
  }

  std::vector<std::string> listDevices() override {
    std::vector<std::pair<int, std::string>> found;
    std::error_code ec;
    for (const auto& e : fs::directory_iterator("/dev", ec)) {
      const std::string name = e.path().filename().string();
      if (name.rfind("video", 0) != 0 || name.size() == 5) continue;
      const std::string num = name.substr(5);
      if (!std::all_of(num.begin(), num.end(), [](char c) { return c >= '0' && c <= '9'; }))
        continue;
      found.emplace_back(std::atoi(num.c_str()), e.path().string());
    }
    std::sort(found.begin(), found.end());
    std::vector<std::string> out;
    for (auto& [n, p] : found) out.push_back(p);
    return out;
  }

  std::vector<std::string> aliases(const std::string& device) override {
    std::vector<std::string> out;
    const std::string target = resolve(device);
    for (const char* dir : {"/dev/v4l/by-id", "/dev/v4l/by-path"}) {
      std::error_code ec;
      for (const auto& e : fs::directory_iterator(dir, ec)) {
        std::error_code ec2;
        if (fs::canonical(e.path(), ec2).string() == target && !ec2)
          out.push_back(e.path().string());
      }
    }
    std::sort(out.begin(), out.end());
    return out;
  }

  std::string resolve(const std::string& path) override {
    std::error_code ec;
    const fs::path p = fs::canonical(path, ec);
    return ec ? path : p.string();
  }
};

}  // namespace

std::shared_ptr<V4l2Io> systemV4l2Io() {
  static const std::shared_ptr<V4l2Io> io = std::make_shared<SystemIo>();
  return io;
}

std::string fourccToString(unsigned int fourcc) {
  std::string s(4, ' ');
  for (int i = 0; i < 4; ++i) {
    const char c = static_cast<char>((fourcc >> (8 * i)) & 0xFF);
    s[static_cast<std::size_t>(i)] = (c >= 0x20 && c < 0x7F) ? c : '?';
  }
  return s;
}

unsigned int fourccFromString(const std::string& s) {
  if (s.size() != 4) return 0;
  unsigned int v = 0;
  for (int i = 0; i < 4; ++i)
    v |= static_cast<unsigned int>(static_cast<unsigned char>(s[static_cast<std::size_t>(i)]))
         << (8 * i);
  return v;
}

}  // namespace polarig::drivers::v4l2
