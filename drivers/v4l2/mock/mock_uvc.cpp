#include "polarig/drivers/v4l2/mock_uvc.h"

#include <sys/mman.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstring>

namespace polarig::drivers::v4l2::mock {
namespace {

constexpr std::uint32_t kOffsetStride = 0x100000;  // fake mmap offsets, one per buffer
// Timestamps not on CLOCK_MONOTONIC look like wall-clock time (about 2026).
constexpr TimeNs kForeignClockOffset = 1'796'000'000LL * kSecond;

TimeNs steadyNow() { return SteadyClock::instance().now(); }

void copyText(__u8* dst, std::size_t n, const std::string& s) {
  std::memset(dst, 0, n);
  std::memcpy(dst, s.data(), std::min(n - 1, s.size()));
}

int fail(int err) {
  errno = err;
  return -1;
}

std::size_t bytesPerPixel(std::uint32_t fourcc) { return fourcc == V4L2_PIX_FMT_GREY ? 1 : 2; }

}  // namespace

std::vector<MockFormat> MockUvcSpec::defaultFormats() {
  const std::vector<std::pair<std::uint32_t, std::uint32_t>> sizes = {
      {64, 48}, {160, 120}, {320, 240}, {640, 480}};
  return {{V4L2_PIX_FMT_YUYV, "YUYV 4:2:2", sizes},
          {V4L2_PIX_FMT_GREY, "8-bit Greyscale", sizes},
          {V4L2_PIX_FMT_Y16, "16-bit Greyscale", sizes}};
}

MockUvcIo::MockUvcIo() = default;
MockUvcIo::~MockUvcIo() = default;

void MockUvcIo::reset(Device& d) {
  const MockFormat& f = d.spec.formats.front();
  d.fourcc = f.fourcc;
  d.width = f.sizes.front().first;
  d.height = f.sizes.front().second;
  d.bpl = d.width * static_cast<std::uint32_t>(bytesPerPixel(d.fourcc)) + d.spec.row_padding;
  d.sizeimage = d.bpl * d.height;
  d.fps = d.spec.fps.empty() ? 30 : d.spec.fps.front();
  d.exposure_auto = V4L2_EXPOSURE_APERTURE_PRIORITY;
  d.exposure_abs = 156;
  d.buffers.clear();
  d.owner_fd = -1;
  d.queued.clear();
  d.done.clear();
  d.streaming = false;
  d.next_frame = 0;
  d.queue_error = false;
  d.eio_when_gone = false;
}

void MockUvcIo::addDevice(const std::string& path, MockUvcSpec spec) {
  std::lock_guard<std::mutex> g(mutex_);
  const bool existed = devices_.count(path) != 0;
  Device& d = devices_[path];
  const int generation = existed ? d.generation + 1 : 0;  // old descriptors stay dead
  d = Device{};
  d.generation = generation;
  d.spec = std::move(spec);
  reset(d);
}

void MockUvcIo::unplug(const std::string& path, bool queue_error_first) {
  std::lock_guard<std::mutex> g(mutex_);
  Device& d = devices_.at(path);
  d.present = false;
  d.eio_when_gone = queue_error_first;
  ++d.generation;
  d.streaming = false;
  cv_.notify_all();
}

void MockUvcIo::replug(const std::string& path) {
  std::lock_guard<std::mutex> g(mutex_);
  Device& d = devices_.at(path);
  d.present = true;
  ++d.generation;
  reset(d);
  cv_.notify_all();
}

void MockUvcIo::queueError(const std::string& path) {
  std::lock_guard<std::mutex> g(mutex_);
  devices_.at(path).queue_error = true;
  cv_.notify_all();
}

void MockUvcIo::failDqbuf(const std::string& path, int err, int count) {
  std::lock_guard<std::mutex> g(mutex_);
  Device& d = devices_.at(path);
  d.fail_err = err;
  d.fail_count = count;
  cv_.notify_all();
}

void MockUvcIo::flagErrorFrames(const std::string& path, int count) {
  std::lock_guard<std::mutex> g(mutex_);
  devices_.at(path).error_frames = count;
}

void MockUvcIo::shortFrames(const std::string& path, int count) {
  std::lock_guard<std::mutex> g(mutex_);
  devices_.at(path).short_frames = count;
}

MockStats MockUvcIo::stats(const std::string& path) const {
  std::lock_guard<std::mutex> g(mutex_);
  const Device& d = devices_.at(path);
  MockStats s = d.stats;
  s.open_fds = 0;
  for (const auto& [fd, f] : fds_)
    if (f.path == path) ++s.open_fds;
  s.mapped = 0;
  for (const auto& [addr, p] : maps_)
    if (p == path) ++s.mapped;
  s.fourcc = d.fourcc;
  s.width = d.width;
  s.height = d.height;
  s.fps = d.fps;
  s.exposure_auto = d.exposure_auto;
  s.exposure_abs = d.exposure_abs;
  return s;
}

MockUvcIo::Device* MockUvcIo::live(int fd, int& err) {
  auto it = fds_.find(fd);
  if (it == fds_.end()) {
    err = EBADF;
    return nullptr;
  }
  Device& d = devices_.at(it->second.path);
  if (!d.present || d.generation != it->second.generation) {
    err = ENODEV;
    return nullptr;
  }
  return &d;
}

TimeNs MockUvcIo::exposure(const Device& d) const {
  if (d.exposure_auto == V4L2_EXPOSURE_MANUAL)
    return static_cast<TimeNs>(d.exposure_abs) * 100 * kMicrosecond;
  return period(d) / 2;  // what "automatic" settled on
}

// Completes every frame whose readout has finished by `now`: into the next
// queued buffer, or lost (a sequence gap) when none is queued.
void MockUvcIo::advance(Device& d, TimeNs now) {
  if (!d.streaming || !d.present) return;
  const TimeNs p = period(d), x = exposure(d);
  for (;;) {
    const TimeNs e = d.t0 + static_cast<TimeNs>(d.next_frame) * p;
    const TimeNs ready = e + x + d.spec.transfer_ns;
    if (ready > now) break;
    const std::uint64_t seq = d.next_frame++;
    if (d.queued.empty()) {
      ++d.stats.frames_dropped_driver;
      continue;
    }
    const std::size_t i = d.queued.front();
    d.queued.pop_front();
    fill(d, d.buffers[i], seq, e, ready);
    d.buffers[i].state = Buffer::State::Done;
    d.done.push_back(i);
  }
}

void MockUvcIo::fill(Device& d, Buffer& b, std::uint64_t seq, TimeNs exposure_start, TimeNs done) {
  std::uint8_t* mem = b.mem->data();
  const std::uint32_t bits = static_cast<std::uint32_t>(d.spec.y16_bits);
  const std::uint32_t mask16 = (1u << bits) - 1;
  for (std::uint32_t y = 0; y < d.height; ++y) {
    std::uint8_t* row = mem + static_cast<std::size_t>(y) * d.bpl;
    for (std::uint32_t x = 0; x < d.width; ++x) {
      const std::uint32_t v = patternValue(seq, x, y);
      switch (d.fourcc) {
        case V4L2_PIX_FMT_GREY:
          row[x] = static_cast<std::uint8_t>(v & 0xFF);
          break;
        case V4L2_PIX_FMT_YUYV:
          row[2 * x] = static_cast<std::uint8_t>(v & 0xFF);
          row[2 * x + 1] = 128;
          break;
        default: {
          const std::uint32_t s = (v & mask16) << (16 - bits);
          row[2 * x] = static_cast<std::uint8_t>(s & 0xFF);
          row[2 * x + 1] = static_cast<std::uint8_t>(s >> 8);
        }
      }
    }
    std::memset(row + d.width * bytesPerPixel(d.fourcc), 0xEE, d.spec.row_padding);
  }
  v4l2_buffer& info = b.info;
  info.bytesused = d.sizeimage;
  if (d.short_frames > 0) {
    --d.short_frames;
    info.bytesused = d.sizeimage / 2;
  }
  info.flags = d.spec.timestamp_flags | V4L2_BUF_FLAG_DONE | V4L2_BUF_FLAG_MAPPED;
  if (d.error_frames > 0) {
    --d.error_frames;
    info.flags |= V4L2_BUF_FLAG_ERROR;
  }
  info.sequence = static_cast<__u32>(seq);
  info.field = V4L2_FIELD_NONE;
  TimeNs ts = exposure_start;
  if ((d.spec.timestamp_flags & V4L2_BUF_FLAG_TIMESTAMP_MASK) != V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC)
    ts += kForeignClockOffset;
  else if ((d.spec.timestamp_flags & V4L2_BUF_FLAG_TSTAMP_SRC_MASK) == V4L2_BUF_FLAG_TSTAMP_SRC_EOF)
    ts = done;
  info.timestamp.tv_sec = static_cast<decltype(info.timestamp.tv_sec)>(ts / kSecond);
  info.timestamp.tv_usec =
      static_cast<decltype(info.timestamp.tv_usec)>((ts % kSecond) / kMicrosecond);
  ++d.stats.frames_filled;
}

int MockUvcIo::open(const std::string& path, int /*flags*/) {
  std::lock_guard<std::mutex> g(mutex_);
  auto it = devices_.find(path);
  if (it == devices_.end() || !it->second.present) return fail(ENOENT);
  const int fd = next_fd_++;
  fds_[fd] = Fd{path, it->second.generation};
  return fd;
}

int MockUvcIo::close(int fd) {
  std::lock_guard<std::mutex> g(mutex_);
  auto it = fds_.find(fd);
  if (it == fds_.end()) return fail(EBADF);
  Device& d = devices_.at(it->second.path);
  if (d.owner_fd == fd && d.generation == it->second.generation) {
    // Closing the queue's owner stops streaming and frees its buffers.
    d.streaming = false;
    d.buffers.clear();
    d.queued.clear();
    d.done.clear();
    d.owner_fd = -1;
  }
  fds_.erase(it);
  cv_.notify_all();
  return 0;
}

void MockUvcIo::setFormat(Device& d, v4l2_pix_format& px, bool apply) {
  // Like uvcvideo: an unknown format becomes the first one, a size the nearest.
  const MockFormat* f = &d.spec.formats.front();
  for (const MockFormat& m : d.spec.formats)
    if (m.fourcc == px.pixelformat) f = &m;
  auto best = f->sizes.front();
  long best_d = -1;
  for (const auto& s : f->sizes) {
    const long dist = std::labs(static_cast<long>(s.first) - static_cast<long>(px.width)) +
                      std::labs(static_cast<long>(s.second) - static_cast<long>(px.height));
    if (best_d < 0 || dist < best_d) {
      best = s;
      best_d = dist;
    }
  }
  px.pixelformat = f->fourcc;
  px.width = best.first;
  px.height = best.second;
  px.field = V4L2_FIELD_NONE;
  px.bytesperline =
      px.width * static_cast<std::uint32_t>(bytesPerPixel(px.pixelformat)) + d.spec.row_padding;
  px.sizeimage = px.bytesperline * px.height;
  px.colorspace = V4L2_COLORSPACE_SRGB;
  if (apply) {
    d.fourcc = px.pixelformat;
    d.width = px.width;
    d.height = px.height;
    d.bpl = px.bytesperline;
    d.sizeimage = px.sizeimage;
  }
}

int MockUvcIo::ioctl(int fd, unsigned long request, void* arg) {
  std::lock_guard<std::mutex> g(mutex_);
  int err = 0;
  Device* d = live(fd, err);
  if (!d) {
    auto it = fds_.find(fd);
    if (err == ENODEV && request == VIDIOC_DQBUF && devices_.at(it->second.path).eio_when_gone)
      return fail(EIO);
    return fail(err);
  }
  return doIoctl(*d, fd, request, arg);
}

int MockUvcIo::doIoctl(Device& d, int fd, unsigned long request, void* arg) {
  switch (request) {
    case VIDIOC_QUERYCAP: {
      auto* c = static_cast<v4l2_capability*>(arg);
      std::memset(c, 0, sizeof *c);
      copyText(c->driver, sizeof c->driver, d.spec.driver);
      copyText(c->card, sizeof c->card, d.spec.card);
      copyText(c->bus_info, sizeof c->bus_info, d.spec.bus);
      c->version = (6u << 16) | (1u << 8);
      c->device_caps = d.spec.device_caps;
      c->capabilities = d.spec.device_caps | V4L2_CAP_DEVICE_CAPS;
      return 0;
    }
    case VIDIOC_ENUM_FMT: {
      auto* f = static_cast<v4l2_fmtdesc*>(arg);
      if (f->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || f->index >= d.spec.formats.size())
        return fail(EINVAL);
      const MockFormat& m = d.spec.formats[f->index];
      f->pixelformat = m.fourcc;
      f->flags = 0;
      copyText(f->description, sizeof f->description, m.description);
      return 0;
    }
    case VIDIOC_ENUM_FRAMESIZES: {
      auto* s = static_cast<v4l2_frmsizeenum*>(arg);
      for (const MockFormat& m : d.spec.formats) {
        if (m.fourcc != s->pixel_format) continue;
        if (s->index >= m.sizes.size()) return fail(EINVAL);
        s->type = V4L2_FRMSIZE_TYPE_DISCRETE;
        s->discrete.width = m.sizes[s->index].first;
        s->discrete.height = m.sizes[s->index].second;
        return 0;
      }
      return fail(EINVAL);
    }
    case VIDIOC_G_FMT: {
      auto* f = static_cast<v4l2_format*>(arg);
      if (f->type != V4L2_BUF_TYPE_VIDEO_CAPTURE) return fail(EINVAL);
      std::memset(&f->fmt.pix, 0, sizeof f->fmt.pix);
      f->fmt.pix.pixelformat = d.fourcc;
      f->fmt.pix.width = d.width;
      f->fmt.pix.height = d.height;
      f->fmt.pix.bytesperline = d.bpl;
      f->fmt.pix.sizeimage = d.sizeimage;
      f->fmt.pix.field = V4L2_FIELD_NONE;
      return 0;
    }
    case VIDIOC_S_FMT:
    case VIDIOC_TRY_FMT: {
      auto* f = static_cast<v4l2_format*>(arg);
      if (f->type != V4L2_BUF_TYPE_VIDEO_CAPTURE) return fail(EINVAL);
      const bool apply = request == VIDIOC_S_FMT;
      if (apply && (d.streaming || !d.buffers.empty())) return fail(EBUSY);
      setFormat(d, f->fmt.pix, apply);
      return 0;
    }
    case VIDIOC_G_PARM:
    case VIDIOC_S_PARM: {
      auto* p = static_cast<v4l2_streamparm*>(arg);
      if (p->type != V4L2_BUF_TYPE_VIDEO_CAPTURE) return fail(EINVAL);
      if (request == VIDIOC_S_PARM && d.spec.timeperframe && !d.spec.fps.empty()) {
        if (d.streaming) return fail(EBUSY);
        const auto& t = p->parm.capture.timeperframe;
        const double want =
            t.numerator == 0 ? d.fps : static_cast<double>(t.denominator) / t.numerator;
        double best = d.spec.fps.front();
        for (double f : d.spec.fps)
          if (std::abs(f - want) < std::abs(best - want)) best = f;
        d.fps = best;
      }
      std::memset(&p->parm, 0, sizeof p->parm);
      p->parm.capture.capability = d.spec.timeperframe ? V4L2_CAP_TIMEPERFRAME : 0;
      p->parm.capture.timeperframe.numerator = 1000;
      p->parm.capture.timeperframe.denominator = static_cast<__u32>(std::lround(d.fps * 1000));
      p->parm.capture.readbuffers = 0;
      return 0;
    }
    case VIDIOC_QUERYCTRL: {
      auto* q = static_cast<v4l2_queryctrl*>(arg);
      if (!d.spec.exposure_control) return fail(EINVAL);
      if (q->id == V4L2_CID_EXPOSURE_ABSOLUTE) {
        q->type = V4L2_CTRL_TYPE_INTEGER;
        copyText(q->name, sizeof q->name, "Exposure Time, Absolute");
        q->minimum = d.spec.exposure_min;
        q->maximum = d.spec.exposure_max;
        q->step = d.spec.exposure_step;
        q->default_value = 156;
        q->flags = 0;
        return 0;
      }
      if (q->id == V4L2_CID_EXPOSURE_AUTO) {
        q->type = V4L2_CTRL_TYPE_MENU;
        copyText(q->name, sizeof q->name, "Auto Exposure");
        q->minimum = 0;
        q->maximum = 3;
        q->step = 1;
        q->default_value = V4L2_EXPOSURE_APERTURE_PRIORITY;
        q->flags = 0;
        return 0;
      }
      return fail(EINVAL);
    }
    case VIDIOC_G_CTRL:
    case VIDIOC_S_CTRL: {
      auto* c = static_cast<v4l2_control*>(arg);
      if (!d.spec.exposure_control) return fail(EINVAL);
      const bool set = request == VIDIOC_S_CTRL;
      if (c->id == V4L2_CID_EXPOSURE_AUTO) {
        if (set) {
          if (c->value != V4L2_EXPOSURE_MANUAL && c->value != V4L2_EXPOSURE_APERTURE_PRIORITY)
            return fail(EINVAL);
          d.exposure_auto = c->value;
        } else {
          c->value = d.exposure_auto;
        }
        return 0;
      }
      if (c->id == V4L2_CID_EXPOSURE_ABSOLUTE) {
        if (set) {
          // uvcvideo clamps to the range and rounds to the step.
          std::int32_t v = std::clamp(c->value, d.spec.exposure_min, d.spec.exposure_max);
          const std::int32_t step = std::max(1, d.spec.exposure_step);
          v = d.spec.exposure_min + (v - d.spec.exposure_min + step / 2) / step * step;
          d.exposure_abs = std::min(v, d.spec.exposure_max);
        } else {
          c->value = d.exposure_abs;
        }
        return 0;
      }
      return fail(EINVAL);
    }
    case VIDIOC_REQBUFS: {
      auto* r = static_cast<v4l2_requestbuffers*>(arg);
      if (r->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || r->memory != V4L2_MEMORY_MMAP)
        return fail(EINVAL);
      if (d.owner_fd >= 0 && d.owner_fd != fd) return fail(EBUSY);
      if (d.streaming) return fail(EBUSY);
      d.buffers.clear();
      d.queued.clear();
      d.done.clear();
      d.owner_fd = -1;
      if (r->count == 0) return 0;
      r->count = std::min(r->count, d.spec.max_buffers);
      for (std::uint32_t i = 0; i < r->count; ++i) {
        Buffer b;
        b.mem = std::make_shared<std::vector<std::uint8_t>>(d.sizeimage);
        memory_.push_back(b.mem);
        b.offset = i * kOffsetStride;
        b.info.index = i;
        b.info.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
        b.info.memory = V4L2_MEMORY_MMAP;
        b.info.length = d.sizeimage;
        b.info.m.offset = b.offset;
        b.info.flags = d.spec.timestamp_flags;
        d.buffers.push_back(std::move(b));
      }
      d.owner_fd = fd;
      return 0;
    }
    case VIDIOC_QUERYBUF:
    case VIDIOC_QBUF: {
      auto* b = static_cast<v4l2_buffer*>(arg);
      if (b->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || b->memory != V4L2_MEMORY_MMAP ||
          b->index >= d.buffers.size())
        return fail(EINVAL);
      Buffer& buf = d.buffers[b->index];
      if (request == VIDIOC_QUERYBUF) {
        *b = buf.info;
        b->flags = d.spec.timestamp_flags |
                   (buf.state == Buffer::State::Queued ? V4L2_BUF_FLAG_QUEUED : 0u);
        return 0;
      }
      if (d.owner_fd != fd) return fail(EBUSY);
      if (buf.state != Buffer::State::User) return fail(EINVAL);
      buf.state = Buffer::State::Queued;
      d.queued.push_back(b->index);
      return 0;
    }
    case VIDIOC_DQBUF: {
      auto* b = static_cast<v4l2_buffer*>(arg);
      if (b->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || b->memory != V4L2_MEMORY_MMAP)
        return fail(EINVAL);
      if (d.fail_count > 0) {
        --d.fail_count;
        return fail(d.fail_err);
      }
      if (!d.streaming) return fail(EINVAL);
      if (d.queue_error) return fail(EIO);
      advance(d, steadyNow());
      if (d.done.empty()) return fail(EAGAIN);
      const std::size_t i = d.done.front();
      d.done.pop_front();
      d.buffers[i].state = Buffer::State::User;
      *b = d.buffers[i].info;
      ++d.stats.dqbufs;
      return 0;
    }
    case VIDIOC_STREAMON: {
      if (*static_cast<int*>(arg) != V4L2_BUF_TYPE_VIDEO_CAPTURE || d.buffers.empty())
        return fail(EINVAL);
      if (d.owner_fd != fd) return fail(EBUSY);
      if (!d.streaming) {
        d.streaming = true;
        d.t0 = steadyNow();
        d.next_frame = 0;
        ++d.stats.streamons;
        cv_.notify_all();
      }
      return 0;
    }
    case VIDIOC_STREAMOFF: {
      if (*static_cast<int*>(arg) != V4L2_BUF_TYPE_VIDEO_CAPTURE) return fail(EINVAL);
      // Like vb2: every buffer returns to the application, queued or done.
      d.streaming = false;
      d.queue_error = false;
      d.queued.clear();
      d.done.clear();
      for (Buffer& b : d.buffers) b.state = Buffer::State::User;
      ++d.stats.streamoffs;
      cv_.notify_all();
      return 0;
    }
    default:
      return fail(ENOTTY);
  }
}

void* MockUvcIo::mmap(std::size_t length, int /*prot*/, int flags, int fd, off_t offset) {
  std::lock_guard<std::mutex> g(mutex_);
  int err = 0;
  Device* d = live(fd, err);
  if (!d) {
    errno = err;
    return MAP_FAILED;
  }
  if (!(flags & MAP_SHARED)) {
    errno = EINVAL;
    return MAP_FAILED;
  }
  for (Buffer& b : d->buffers) {
    if (static_cast<off_t>(b.offset) == offset && length <= b.mem->size()) {
      void* addr = b.mem->data();
      maps_[addr] = fds_.at(fd).path;
      return addr;
    }
  }
  errno = EINVAL;
  return MAP_FAILED;
}

int MockUvcIo::munmap(void* addr, std::size_t /*length*/) {
  std::lock_guard<std::mutex> g(mutex_);
  if (maps_.erase(addr) == 0) return fail(EINVAL);
  return 0;
}

int MockUvcIo::poll(struct pollfd* fds, nfds_t nfds, int timeout_ms) {
  if (nfds != 1) return fail(EINVAL);  // the back end polls its one node
  pollfd& p = fds[0];
  p.revents = 0;
  const TimeNs deadline = steadyNow() + static_cast<TimeNs>(timeout_ms) * kMillisecond;
  std::unique_lock<std::mutex> lk(mutex_);
  for (;;) {
    auto it = fds_.find(p.fd);
    if (it == fds_.end()) {
      p.revents = POLLNVAL;
      return 1;
    }
    Device& d = devices_.at(it->second.path);
    if (!d.present || d.generation != it->second.generation) {
      p.revents = POLLERR | POLLHUP;
      return 1;
    }
    if (d.fail_count > 0 || d.queue_error) {
      p.revents = POLLIN | POLLERR;
      return 1;
    }
    const TimeNs t = steadyNow();
    advance(d, t);
    if (!d.done.empty()) {
      p.revents = POLLIN | POLLRDNORM;
      return 1;
    }
    if (!d.streaming) {  // vb2: polling a queue that is not streaming is an error
      p.revents = POLLERR;
      return 1;
    }
    if (t >= deadline) return 0;
    const TimeNs next_ready =
        d.t0 + static_cast<TimeNs>(d.next_frame) * period(d) + exposure(d) + d.spec.transfer_ns;
    const TimeNs wake = std::min(deadline, d.queued.empty() ? deadline : next_ready);
    cv_.wait_for(lk, std::chrono::nanoseconds(std::max<TimeNs>(wake - t, 0) + 50 * kMicrosecond));
  }
}

std::vector<std::string> MockUvcIo::listDevices() {
  std::lock_guard<std::mutex> g(mutex_);
  std::vector<std::string> out;
  for (const auto& [path, d] : devices_)
    if (d.present) out.push_back(path);
  return out;
}

}  // namespace polarig::drivers::v4l2::mock
