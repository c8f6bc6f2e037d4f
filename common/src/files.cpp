#include "polarig/common/files.h"

#include <fcntl.h>
#include <stdio.h>  // renameat2
#include <sys/stat.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <cstring>
#include <fstream>
#include <sstream>

namespace polarig {

namespace fs = std::filesystem;

namespace {

Error storageError(const fs::path& path, const char* what, int err) {
  return makeError(ErrorCode::Storage, err == ENOSPC ? "disk_full" : "io_error",
                   std::string("cannot ") + what + " " + path.string() + ": " + std::strerror(err));
}

Status writeAll(int fd, std::string_view bytes, const fs::path& path) {
  const char* p = bytes.data();
  std::size_t left = bytes.size();
  while (left > 0) {
    const ssize_t n = ::write(fd, p, left);
    if (n < 0) {
      if (errno == EINTR) continue;
      return storageError(path, "write", errno);
    }
    p += n;
    left -= static_cast<std::size_t>(n);
  }
  return {};
}

// Unique within the process and across processes (pid), so concurrent writers
// of the same target never share a temporary file.
fs::path tempPathFor(const fs::path& path) {
  static std::atomic<unsigned> counter{0};
  return path.parent_path() /
         ("." + path.filename().string() + ".tmp." + std::to_string(::getpid()) + "." +
          std::to_string(counter.fetch_add(1)));
}

std::atomic<mode_t> g_file_mode{0640};
std::atomic<mode_t> g_dir_mode{0750};
std::atomic<gid_t> g_group{static_cast<gid_t>(-1)};

}  // namespace

void setFileModes(const FileModes& modes) {
  g_file_mode = modes.file & 07777;
  g_dir_mode = modes.dir & 07777;
  g_group = modes.group;
}

FileModes fileModes() { return {g_file_mode.load(), g_dir_mode.load(), g_group.load()}; }

Status applyFileModes(const fs::path& path, bool is_dir) {
  const FileModes m = fileModes();
  if (m.group != static_cast<gid_t>(-1) && ::chown(path.c_str(), static_cast<uid_t>(-1), m.group) != 0)
    return storageError(path, "set the group of", errno);
  // After chown, which clears set-id bits.
  if (::chmod(path.c_str(), is_dir ? m.dir : m.file) != 0) return storageError(path, "set the mode of", errno);
  return {};
}

Status writeFileAtomic(const fs::path& path, std::string_view bytes, bool sync) {
  return writeFileAtomic2(path, bytes, {}, sync);
}

Status writeFileAtomic2(const fs::path& path, std::string_view header, std::string_view body,
                        bool sync) {
  const fs::path tmp = tempPathFor(path);
  const FileModes modes = fileModes();
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, modes.file);
  if (fd < 0) return storageError(tmp, "create", errno);
  Status st;
  // The umask may have narrowed the mode; the policy is exact.
  if (modes.group != static_cast<gid_t>(-1) && ::fchown(fd, static_cast<uid_t>(-1), modes.group) != 0)
    st = storageError(tmp, "set the group of", errno);
  if (st && ::fchmod(fd, modes.file) != 0) st = storageError(tmp, "set the mode of", errno);
  if (st) st = writeAll(fd, header, tmp);
  if (st) st = writeAll(fd, body, tmp);
  if (st && sync && ::fdatasync(fd) != 0) st = storageError(tmp, "flush", errno);
  if (::close(fd) != 0 && st) st = storageError(tmp, "close", errno);
  if (st && ::rename(tmp.c_str(), path.c_str()) != 0) st = storageError(path, "rename into", errno);
  if (!st) {
    ::unlink(tmp.c_str());
    return st;
  }
  if (sync) return syncDirectory(path.parent_path());
  return {};
}

Status syncDirectory(const fs::path& dir) {
  const int fd = ::open(dir.empty() ? "." : dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd < 0) return storageError(dir, "open directory", errno);
  const int rc = ::fsync(fd);
  const int err = errno;
  ::close(fd);
  if (rc != 0) return storageError(dir, "sync directory", err);
  return {};
}

Status makeDirectories(const fs::path& dir) {
  std::error_code ec;
  if (fs::is_directory(dir, ec)) return {};
  // Parents first, then this one, each made with the policy's mode.
  const fs::path parent = dir.parent_path();
  if (!parent.empty() && parent != dir)
    if (Status st = makeDirectories(parent); !st) return st;
  if (::mkdir(dir.c_str(), fileModes().dir) != 0) {
    if (errno == EEXIST && fs::is_directory(dir, ec)) return {};  // made meanwhile
    return storageError(dir, "create directory", errno);
  }
  return applyFileModes(dir, true);
}

Result<std::string> readFile(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return storageError(path, "read", errno ? errno : ENOENT);
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

bool isValidName(std::string_view name) {
  if (name.empty() || name.size() > 64) return false;
  if (name.front() == '.' || name.front() == '-') return false;
  for (char c : name) {
    const bool ok = (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') ||
                    c == '.' || c == '_' || c == '-';
    if (!ok) return false;
  }
  return true;
}

Status replaceDirectory(const fs::path& tmp, const fs::path& target) {
  std::error_code ec;
  if (fs::exists(target, ec)) {
    if (::renameat2(AT_FDCWD, tmp.c_str(), AT_FDCWD, target.c_str(), RENAME_EXCHANGE) == 0) {
      fs::remove_all(tmp, ec);  // now holds the old outputs
      return {};
    }
    // No RENAME_EXCHANGE on this file system: move the old one aside first.
    const fs::path aside = tmp.string() + ".old";
    if (::rename(target.c_str(), aside.c_str()) != 0)
      return makeError(ErrorCode::Storage, "io_error", "cannot move aside " + target.string() + ": " + std::strerror(errno));
    if (::rename(tmp.c_str(), target.c_str()) != 0) {
      const int err = errno;
      ::rename(aside.c_str(), target.c_str());
      return makeError(ErrorCode::Storage, "io_error", "cannot rename into " + target.string() + ": " + std::strerror(err));
    }
    fs::remove_all(aside, ec);
    return {};
  }
  if (::rename(tmp.c_str(), target.c_str()) != 0)
    return makeError(ErrorCode::Storage, "io_error", "cannot rename into " + target.string() + ": " + std::strerror(errno));
  return {};
}

}  // namespace polarig
