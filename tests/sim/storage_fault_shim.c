/* LD_PRELOAD shim that makes the storage path fail on demand, for
 * tests/sim/storage_faults_test.cpp. Files whose path contains
 * $POLARIG_FAULT_PATH (e.g. "/frames/") are tracked from open() to close();
 * while the file $POLARIG_FAULT_CONTROL exists, its first word decides what
 * their calls return:
 *   enospc  write()/pwrite() fail with ENOSPC (a full disk)
 *   eio     fsync()/fdatasync() fail with EIO (a dying disk)
 *   full    statvfs() of any path reports 1 MiB free (a nearly full disk)
 * and anything else (or no file) lets them through. The test arms and
 * disarms the fault by writing and removing the control file, so one daemon
 * sees a failing disk and then a healthy one. Thread-safe (one flag per fd). */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <stdarg.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/statvfs.h>
#include <sys/types.h>
#include <unistd.h>

#define MAX_FD 65536
static atomic_char tracked[MAX_FD];

#define REAL(name)                        \
  static __typeof__(&name) real_##name;   \
  if (!real_##name) real_##name = (__typeof__(&name))dlsym(RTLD_NEXT, #name)

enum { FAULT_NONE, FAULT_ENOSPC, FAULT_EIO, FAULT_FULL };

static int matches(const char* path) {
  const char* pattern = getenv("POLARIG_FAULT_PATH");
  return path && pattern && *pattern && strstr(path, pattern) != NULL;
}

static void track(int fd, const char* path) {
  if (fd >= 0 && fd < MAX_FD) atomic_store(&tracked[fd], (char)matches(path));
}

static int armed(void) {
  const char* control = getenv("POLARIG_FAULT_CONTROL");
  if (!control) return FAULT_NONE;
  REAL(open);
  REAL(read);
  const int cfd = real_open(control, O_RDONLY | O_CLOEXEC);
  if (cfd < 0) return FAULT_NONE;
  char word[16] = {0};
  const ssize_t n = real_read(cfd, word, sizeof word - 1);
  close(cfd);
  if (n <= 0) return FAULT_NONE;
  if (strncmp(word, "enospc", 6) == 0) return FAULT_ENOSPC;
  if (strncmp(word, "eio", 3) == 0) return FAULT_EIO;
  if (strncmp(word, "full", 4) == 0) return FAULT_FULL;
  return FAULT_NONE;
}

static int fault_for(int fd) {
  if (fd < 0 || fd >= MAX_FD || !atomic_load(&tracked[fd])) return FAULT_NONE;
  return armed();
}


int open(const char* path, int flags, ...) {
  REAL(open);
  mode_t mode = 0;
  if (flags & (O_CREAT | O_TMPFILE)) {
    va_list ap;
    va_start(ap, flags);
    mode = (mode_t)va_arg(ap, int);
    va_end(ap);
  }
  const int fd = real_open(path, flags, mode);
  track(fd, path);
  return fd;
}

int open64(const char* path, int flags, ...) {
  REAL(open64);
  mode_t mode = 0;
  if (flags & (O_CREAT | O_TMPFILE)) {
    va_list ap;
    va_start(ap, flags);
    mode = (mode_t)va_arg(ap, int);
    va_end(ap);
  }
  const int fd = real_open64(path, flags, mode);
  track(fd, path);
  return fd;
}

int openat(int dirfd, const char* path, int flags, ...) {
  REAL(openat);
  mode_t mode = 0;
  if (flags & (O_CREAT | O_TMPFILE)) {
    va_list ap;
    va_start(ap, flags);
    mode = (mode_t)va_arg(ap, int);
    va_end(ap);
  }
  const int fd = real_openat(dirfd, path, flags, mode);
  track(fd, path);
  return fd;
}

int close(int fd) {
  REAL(close);
  if (fd >= 0 && fd < MAX_FD) atomic_store(&tracked[fd], 0);
  return real_close(fd);
}

ssize_t write(int fd, const void* buf, size_t count) {
  REAL(write);
  if (fault_for(fd) == FAULT_ENOSPC) {
    errno = ENOSPC;
    return -1;
  }
  return real_write(fd, buf, count);
}

ssize_t pwrite(int fd, const void* buf, size_t count, off_t offset) {
  REAL(pwrite);
  if (fault_for(fd) == FAULT_ENOSPC) {
    errno = ENOSPC;
    return -1;
  }
  return real_pwrite(fd, buf, count, offset);
}

int fsync(int fd) {
  REAL(fsync);
  if (fault_for(fd) == FAULT_EIO) {
    errno = EIO;
    return -1;
  }
  return real_fsync(fd);
}

int fdatasync(int fd) {
  REAL(fdatasync);
  if (fault_for(fd) == FAULT_EIO) {
    errno = EIO;
    return -1;
  }
  return real_fdatasync(fd);
}

static void shrink(struct statvfs* buf) {
  if (armed() != FAULT_FULL) return;
  const unsigned long block = buf->f_frsize ? buf->f_frsize : 4096;
  buf->f_bavail = (1ul << 20) / block;
  if (buf->f_bfree > buf->f_bavail) buf->f_bfree = buf->f_bavail;
}

int statvfs(const char* path, struct statvfs* buf) {
  REAL(statvfs);
  const int rc = real_statvfs(path, buf);
  if (rc == 0) shrink(buf);
  return rc;
}

/* Same layout as struct statvfs on LP64 (the only ABI this test runs on). */
int statvfs64(const char* path, struct statvfs64* buf) {
  REAL(statvfs64);
  const int rc = real_statvfs64(path, buf);
  if (rc == 0) shrink((struct statvfs*)buf);
  return rc;
}
