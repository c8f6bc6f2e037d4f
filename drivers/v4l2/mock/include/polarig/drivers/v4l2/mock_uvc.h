// A mocked UVC camera behind the V4L2 seam, for tests on machines with no
// video devices. It behaves like uvcvideo as far as the back end can see:
// QUERYCAP/ENUM_FMT/ENUM_FRAMESIZES, S_FMT that adjusts to the nearest
// supported format and size instead of failing, S_PARM picking the nearest
// frame rate, exposure controls in 100 us units (clamped and rounded), mmap
// buffers, free-running frames in real time (CLOCK_MONOTONIC) from STREAMON
// on, each filled into the next queued buffer or dropped (sequence gap) when
// none is queued, DQBUF with monotonic start-of-exposure timestamps, EAGAIN
// when nothing is ready, and faults: unplug (ENODEV on every call, POLLERR |
// POLLHUP, the node disappears), replug, injected DQBUF errors (EIO, EAGAIN,
// ...), frames flagged V4L2_BUF_FLAG_ERROR, short frames.
// Thread-safety: thread-safe (one mutex; poll waits on a condition variable).
#pragma once

#include <linux/videodev2.h>

#include <condition_variable>
#include <cstdint>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <utility>
#include <vector>

#include "polarig/common/clock.h"
#include "polarig/drivers/v4l2/io.h"

namespace polarig::drivers::v4l2::mock {

struct MockFormat {
  std::uint32_t fourcc = V4L2_PIX_FMT_GREY;
  std::string description;
  std::vector<std::pair<std::uint32_t, std::uint32_t>> sizes;  // discrete, width x height
};

struct MockUvcSpec {
  std::string driver = "uvcvideo";
  std::string card = "Mock UVC Camera";
  std::string bus = "usb-0000:00:14.0-1";
  std::uint32_t device_caps = V4L2_CAP_VIDEO_CAPTURE | V4L2_CAP_STREAMING | V4L2_CAP_EXT_PIX_FORMAT;
  std::vector<MockFormat> formats = defaultFormats();
  std::vector<double> fps = {5, 15, 30, 60, 100};
  bool timeperframe = true;
  bool exposure_control = true;
  std::int32_t exposure_min = 1, exposure_max = 5000, exposure_step = 1;  // 100 us units
  std::uint32_t timestamp_flags = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | V4L2_BUF_FLAG_TSTAMP_SRC_SOE;
  std::uint32_t max_buffers = 32;
  std::uint32_t row_padding = 0;          // bytes of 0xEE after each line (bytesperline > width)
  TimeNs transfer_ns = 1 * kMillisecond;  // end of exposure to buffer done
  int y16_bits = 12;                      // significant bits of a Y16 sample (left-justified)

  static std::vector<MockFormat> defaultFormats();
};

struct MockStats {
  int open_fds = 0;
  int mapped = 0;
  int streamons = 0;
  int streamoffs = 0;
  std::uint64_t frames_filled = 0;
  std::uint64_t frames_dropped_driver = 0;  // completed with no buffer queued
  std::uint64_t dqbufs = 0;
  std::uint32_t fourcc = 0, width = 0, height = 0;
  double fps = 0;
  std::int32_t exposure_auto = 0, exposure_abs = 0;
};

class MockUvcIo final : public V4l2Io {
 public:
  MockUvcIo();
  ~MockUvcIo() override;

  void addDevice(const std::string& path, MockUvcSpec spec = {});
  // The cable is pulled: every fd on it fails with ENODEV, poll reports
  // POLLERR | POLLHUP, the node is gone (open: ENOENT).
  // With queue_error_first, DQBUF says EIO (uvcvideo cancels its queue on
  // disconnect) while every other call says ENODEV.
  void unplug(const std::string& path, bool queue_error_first = false);
  // The queue goes into error (vb2_queue_error): DQBUF fails with EIO and
  // poll reports POLLERR until STREAMOFF.
  void queueError(const std::string& path);
  // Plugged back in: a fresh device (nothing negotiated) at the same node.
  void replug(const std::string& path);
  // The next `count` DQBUF calls fail with `err` (poll reports them ready).
  void failDqbuf(const std::string& path, int err, int count);
  // The next `count` frames carry V4L2_BUF_FLAG_ERROR / half their bytes.
  void flagErrorFrames(const std::string& path, int count);
  void shortFrames(const std::string& path, int count);
  MockStats stats(const std::string& path) const;

  // The pattern the mock writes: frame `seq`, pixel (x, y), before format
  // packing. GREY/YUYV luma = value & 0xFF; Y16 = (value & (2^bits - 1)) << (16 - bits).
  static std::uint32_t patternValue(std::uint64_t seq, std::uint32_t x, std::uint32_t y) {
    return x + 2 * y + 3 * static_cast<std::uint32_t>(seq);
  }

  // --- V4l2Io ------------------------------------------------------------------
  int open(const std::string& path, int flags) override;
  int close(int fd) override;
  int ioctl(int fd, unsigned long request, void* arg) override;
  void* mmap(std::size_t length, int prot, int flags, int fd, off_t offset) override;
  int munmap(void* addr, std::size_t length) override;
  int poll(struct pollfd* fds, nfds_t nfds, int timeout_ms) override;
  std::vector<std::string> listDevices() override;

 private:
  struct Buffer {
    std::shared_ptr<std::vector<std::uint8_t>> mem;
    std::uint32_t offset = 0;
    enum class State { User, Queued, Done } state = State::User;
    v4l2_buffer info{};
  };
  struct Device {
    MockUvcSpec spec;
    bool present = true;
    int generation = 0;
    std::uint32_t fourcc = 0, width = 0, height = 0, bpl = 0, sizeimage = 0;
    double fps = 30;
    std::int32_t exposure_auto = V4L2_EXPOSURE_APERTURE_PRIORITY, exposure_abs = 156;
    std::vector<Buffer> buffers;
    int owner_fd = -1;
    std::deque<std::size_t> queued, done;
    bool streaming = false;
    TimeNs t0 = 0;
    std::uint64_t next_frame = 0;
    int fail_err = 0, fail_count = 0, error_frames = 0, short_frames = 0;
    bool queue_error = false, eio_when_gone = false;
    MockStats stats;
  };
  struct Fd {
    std::string path;
    int generation = 0;
  };

  void reset(Device& d);
  Device* live(int fd, int& err);
  void advance(Device& d, TimeNs now);
  void fill(Device& d, Buffer& b, std::uint64_t seq, TimeNs exposure_start, TimeNs done);
  TimeNs period(const Device& d) const { return static_cast<TimeNs>(1e9 / d.fps); }
  TimeNs exposure(const Device& d) const;
  void setFormat(Device& d, v4l2_pix_format& px, bool apply);
  int doIoctl(Device& d, int fd, unsigned long request, void* arg);

  mutable std::mutex mutex_;
  std::condition_variable cv_;
  std::map<std::string, Device> devices_;
  std::map<int, Fd> fds_;
  int next_fd_ = 1000;
  std::map<void*, std::string> maps_;  // mapped address -> device path
  std::vector<std::shared_ptr<std::vector<std::uint8_t>>>
      memory_;  // kept until the mock dies, as mappings outlive a device
};

}  // namespace polarig::drivers::v4l2::mock
