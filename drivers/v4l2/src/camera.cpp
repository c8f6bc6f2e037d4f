// The "v4l2" camera back end: a UVC (or any V4L2 single-planar capture)
// camera streaming mmap buffers on its own acquisition thread, delivering for
// each rig pulse the free-running frame the software-capture rule picks
// (docs/backends/v4l2.md). All kernel access goes through the V4l2Io seam.
#include <fcntl.h>
#include <linux/videodev2.h>
#include <spdlog/spdlog.h>
#include <sys/mman.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <deque>
#include <optional>
#include <thread>

#include "params.h"
#include "polarig/drivers/v4l2/backends.h"

namespace polarig::drivers {
namespace v4l2 {
namespace {

constexpr int kPollSliceMs = 20;               // stop() is noticed within this
constexpr std::size_t kMaxPendingPulses = 64;  // bound on pulses waiting for a frame
constexpr int kMaxErrorBackoffMs = 20;         // after repeated DQBUF errors

TimeNs now() { return SteadyClock::instance().now(); }

std::string cstr(const __u8* s, std::size_t n) {
  return std::string(reinterpret_cast<const char*>(s),
                     strnlen(reinterpret_cast<const char*>(s), n));
}

bool isLinkLost(int err) { return err == ENODEV || err == ENXIO || err == ENOENT; }

// Camera. Thread-safety: thread-safe; the wrapper serialises control calls,
// pulses arrive on the publishing thread, frames leave on the acquisition
// thread.
class V4l2Camera final : public CameraBackend {
 public:
  V4l2Camera(const DeviceConfig& c, V4l2Params p, std::shared_ptr<V4l2Io> io, PulseBus* bus)
      : id_(c.id), p_(std::move(p)), io_(std::move(io)), bus_(bus) {
    model_.calibration = c.calibration;
    model_.pixel_format = trimmedFourcc();
    model_.bit_depth = p_.bit_depth;
    model_.black_level = 0;
  }
  ~V4l2Camera() override { close(); }

  // --- BackendBase ---------------------------------------------------------
  Status open() override {
    if (fd_ >= 0) return {};
    Status st = openAndNegotiate();
    if (!st) {
      closeDevice();
      return st;
    }
    if (bus_token_ == 0) bus_token_ = bus_->subscribe([this](TimeNs t) { onPulse(t); });
    return {};
  }

  void close() override {
    stop();
    if (bus_token_ != 0) {
      bus_->unsubscribe(bus_token_);
      bus_token_ = 0;
    }
    closeDevice();
  }

  // Reopens (the node may have come back after an unplug), negotiates again
  // and checks it is the same camera as before. A camera that was streaming
  // streams again into the same sink: whoever started it (the sequencer, once
  // at start-up) never has to know it went away.
  Status recover() override {
    if (thread_.joinable()) {  // kept across failed recovers, until stop() or close()
      resume_sink_ = sink_;
      resume_pool_ = pool_;
    }
    stopStreaming();
    closeDevice();
    disconnected_ = false;
    const std::string old_card = card_, old_bus = bus_info_;
    Status st = openAndNegotiate();
    if (!st) {
      closeDevice();
      return std::move(st).error().context("recover");
    }
    if (!old_bus.empty() && (card_ != old_card || bus_info_ != old_bus)) {
      closeDevice();
      return deviceError(id_, "wrong_device",
                         id_ + ": recover: " + p_.device + " is now \"" + card_ + "\" at " +
                             bus_info_ + ", not \"" + old_card + "\" at " + old_bus +
                             " (use a /dev/v4l/by-id path to name the camera itself)");
    }
    counters_.add("reopens");
    if (bus_token_ == 0) bus_token_ = bus_->subscribe([this](TimeNs t) { onPulse(t); });
    if (resume_sink_) {
      FrameSink sink = std::move(resume_sink_);
      resume_sink_ = nullptr;
      return start(std::move(sink), std::move(resume_pool_));
    }
    return {};
  }

  bool disconnected() const override { return disconnected_.load(); }

  nlohmann::json info() const override {
    nlohmann::json j = {
        {"model", card_},
        {"driver", driver_},
        {"bus", bus_info_},
        {"device", p_.device},
        {"resolved_device", resolved_},
        {"pixel_format", fourccToString(p_.fourcc)},
        {"width", model_.calibration.width},
        {"height", model_.calibration.height},
        {"bit_depth", p_.bit_depth},
        {"bytes_per_line", bytes_per_line_},
        {"fps", fps_},
        {"buffers", buffers_.size()},
        {"trigger", "software-capture (UVC has no trigger input)"},
        {"capture_rule",
         p_.rule == CaptureRule::NextExposure ? "next_exposure" : "containing_exposure"},
        {"exposure_us",
         exposure_known_ ? nlohmann::json(nsToMs(exposure_ns_) * 1000.0) : nlohmann::json(nullptr)},
        {"exposure",
         exposure_known_ ? "manual, read back" : "automatic (unknown: a frame interval assumed)"}};
    std::lock_guard<std::mutex> g(note_mutex_);
    j["timestamps"] = timestamp_note_;
    return j;
  }
  nlohmann::json counters() const override { return counters_.toJson(); }

  // --- CameraBackend -------------------------------------------------------
  CameraModel model() const override { return model_; }

  Status start(FrameSink sink, std::shared_ptr<BufferPool> pool) override {
    if (disconnected_)
      return deviceError(id_, "disconnected", id_ + ": " + p_.device + " is gone (start)");
    if (fd_ < 0) return deviceError(id_, "not_open", id_ + ": not open (start)");
    if (thread_.joinable())
      return makeError(ErrorCode::NotAllowed, "already_started",
                       id_ + ": acquisition already running");
    if (!pool || pool->bufferBytes() < model_.frameBytes())
      return deviceError(id_, "bad_pool", id_ + ": frame buffers are smaller than a frame");
    int type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    Status queued;
    for (std::size_t i = 0; queued && i < buffers_.size(); ++i)
      queued = queue(static_cast<unsigned>(i));
    if (queued && io_->ioctl(fd_, VIDIOC_STREAMON, &type) < 0)
      queued = errnoError("VIDIOC_STREAMON", errno);
    if (!queued) {
      io_->ioctl(fd_, VIDIOC_STREAMOFF,
                 &type);  // returns what was queued, so a later start can queue it again
      return queued;
    }
    sink_ = std::move(sink);
    pool_ = std::move(pool);
    have_sequence_ = false;
    sequence_base_ = next_sequence_;
    held_.reset();
    stopping_ = false;
    {
      std::lock_guard<std::mutex> g(pulse_mutex_);
      pulses_.clear();
      accepting_ = true;
    }
    thread_ = std::thread([this] { run(); });
    return {};
  }

  void stop() override {
    resume_sink_ = nullptr;
    resume_pool_.reset();
    stopStreaming();
  }

 private:
  void stopStreaming() {
    if (!thread_.joinable()) return;
    {
      std::lock_guard<std::mutex> g(pulse_mutex_);
      accepting_ = false;
    }
    stopping_ = true;
    thread_.join();  // bounded: the thread polls in kPollSliceMs slices
    {
      std::lock_guard<std::mutex> g(pulse_mutex_);
      if (!pulses_.empty()) counters_.add("pulses_cancelled", pulses_.size());
      pulses_.clear();
    }
    int type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    if (fd_ >= 0 && io_->ioctl(fd_, VIDIOC_STREAMOFF, &type) < 0 && !isLinkLost(errno))
      spdlog::warn("v4l2 camera {}: VIDIOC_STREAMOFF failed: {}", id_, std::strerror(errno));
    sink_ = nullptr;
    pool_.reset();
  }

 private:
  struct Mapped {
    void* addr = nullptr;
    std::size_t length = 0;
  };

  std::string trimmedFourcc() const {
    std::string s = fourccToString(p_.fourcc);
    while (!s.empty() && s.back() == ' ') s.pop_back();
    return s;
  }

  // Translates errno at the driver's edge; a vanished device says
  // "disconnected" so the wrapper moves to Disconnected.
  Error errnoError(const std::string& op, int err) {
    const bool lost = isLinkLost(err);
    if (lost) disconnected_ = true;
    return deviceError(id_,
                       lost           ? "disconnected"
                       : err == EBUSY ? "busy"
                                      : "io_error",
                       id_ + ": " + op + " on " + p_.device + " failed: " + std::strerror(err));
  }

  Status openAndNegotiate() {
    fd_ = io_->open(p_.device, O_RDWR | O_NONBLOCK);
    if (fd_ < 0) return errnoError("open", errno);
    resolved_ = io_->resolve(p_.device);

    v4l2_capability cap{};
    if (io_->ioctl(fd_, VIDIOC_QUERYCAP, &cap) < 0) return errnoError("VIDIOC_QUERYCAP", errno);
    driver_ = cstr(cap.driver, sizeof cap.driver);
    card_ = cstr(cap.card, sizeof cap.card);
    bus_info_ = cstr(cap.bus_info, sizeof cap.bus_info);
    // device_caps describe this node; capabilities the whole physical device.
    const std::uint32_t caps =
        (cap.capabilities & V4L2_CAP_DEVICE_CAPS) ? cap.device_caps : cap.capabilities;
    std::string missing;
    if (!(caps & V4L2_CAP_VIDEO_CAPTURE))
      missing = (caps & V4L2_CAP_VIDEO_CAPTURE_MPLANE) ? "VIDEO_CAPTURE (it is multi-planar only)"
                                                       : "VIDEO_CAPTURE";
    if (!(caps & V4L2_CAP_STREAMING))
      missing += std::string(missing.empty() ? "" : " and ") + "STREAMING";
    if (!missing.empty())
      return deviceError(id_, "unsupported_device",
                         id_ + ": " + p_.device + " (\"" + card_ + "\", driver " + driver_ +
                             ") lacks " + missing +
                             "; the v4l2 back end needs VIDEO_CAPTURE and STREAMING");

    if (Status st = negotiateFormat(); !st) return st;
    if (Status st = negotiateFrameRate(); !st) return st;
    if (Status st = negotiateExposure(); !st) return st;
    return mapBuffers();
  }

  Status negotiateFormat() {
    std::vector<std::uint32_t> offered;
    for (int i = 0; i < 64; ++i) {  // bounded: a broken driver could answer every index
      v4l2_fmtdesc d{};
      d.index = static_cast<__u32>(i);
      d.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      if (io_->ioctl(fd_, VIDIOC_ENUM_FMT, &d) < 0) break;
      offered.push_back(d.pixelformat);
    }
    if (std::find(offered.begin(), offered.end(), p_.fourcc) == offered.end()) {
      std::string list;
      for (std::uint32_t f : offered)
        list += (list.empty() ? "\"" : ", \"") + fourccToString(f) + "\"";
      return deviceError(id_, "format_unsupported",
                         id_ + ": " + p_.device + " does not offer pixel_format \"" +
                             fourccToString(p_.fourcc) + "\"; it offers " +
                             (list.empty() ? "none" : list));
    }
    v4l2_format f{};
    f.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    f.fmt.pix.width = static_cast<__u32>(model_.calibration.width);
    f.fmt.pix.height = static_cast<__u32>(model_.calibration.height);
    f.fmt.pix.pixelformat = p_.fourcc;
    f.fmt.pix.field = V4L2_FIELD_NONE;
    if (io_->ioctl(fd_, VIDIOC_S_FMT, &f) < 0) return errnoError("VIDIOC_S_FMT", errno);
    // Drivers adjust instead of failing: compare what was set with what was asked.
    const auto& px = f.fmt.pix;
    if (px.width != static_cast<__u32>(model_.calibration.width) ||
        px.height != static_cast<__u32>(model_.calibration.height) || px.pixelformat != p_.fourcc)
      return deviceError(
          id_, "format_rejected",
          id_ + ": asked " + p_.device + " for " + std::to_string(model_.calibration.width) + "x" +
              std::to_string(model_.calibration.height) + " " + fourccToString(p_.fourcc) +
              ", the driver set " + std::to_string(px.width) + "x" + std::to_string(px.height) +
              " " + fourccToString(px.pixelformat) +
              " (width and height must match the calibration)");
    if (px.field != V4L2_FIELD_NONE && px.field != V4L2_FIELD_ANY)
      return deviceError(id_, "format_rejected",
                         id_ + ": " + p_.device + " delivers interlaced fields (field " +
                             std::to_string(px.field) + "); only progressive frames are supported");
    const std::size_t min_line = static_cast<std::size_t>(px.width) * bytesPerPixel();
    if (px.bytesperline < min_line ||
        px.sizeimage < static_cast<std::size_t>(px.bytesperline) * px.height)
      return deviceError(id_, "format_rejected",
                         id_ + ": " + p_.device + " reports bytesperline " +
                             std::to_string(px.bytesperline) + " and sizeimage " +
                             std::to_string(px.sizeimage) + ", too small for " +
                             std::to_string(px.width) + "x" + std::to_string(px.height) + " " +
                             fourccToString(px.pixelformat));
    bytes_per_line_ = px.bytesperline;
    return {};
  }

  Status negotiateFrameRate() {
    v4l2_streamparm sp{};
    sp.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    if (io_->ioctl(fd_, VIDIOC_G_PARM, &sp) < 0) return errnoError("VIDIOC_G_PARM", errno);
    if (!(sp.parm.capture.capability & V4L2_CAP_TIMEPERFRAME))
      return deviceError(id_, "fps_unsupported",
                         id_ + ": " + p_.device + " cannot set its frame rate (no TIMEPERFRAME)");
    sp.parm.capture.timeperframe.numerator = 1000;
    sp.parm.capture.timeperframe.denominator = static_cast<__u32>(std::lround(p_.fps * 1000));
    if (io_->ioctl(fd_, VIDIOC_S_PARM, &sp) < 0) return errnoError("VIDIOC_S_PARM", errno);
    const auto& tpf = sp.parm.capture.timeperframe;
    const double got =
        tpf.numerator == 0 ? 0.0 : static_cast<double>(tpf.denominator) / tpf.numerator;
    if (std::abs(got - p_.fps) > 0.01 * p_.fps)
      return deviceError(id_, "fps_rejected",
                         id_ + ": asked " + p_.device + " for fps " + fmtNumber(p_.fps) +
                             ", the driver set " + fmtNumber(got));
    fps_ = got;
    period_ns_ = static_cast<TimeNs>(1e9 / got);
    return {};
  }

  Status setControl(std::uint32_t id, std::int32_t value, const char* name) {
    v4l2_control c{};
    c.id = id;
    c.value = value;
    if (io_->ioctl(fd_, VIDIOC_S_CTRL, &c) < 0) {
      const int err = errno;
      if (err == EINVAL || err == ERANGE)
        return deviceError(id_, "exposure_unsupported",
                           id_ + ": " + p_.device + " refused " + name + " = " +
                               std::to_string(value) + " (" + std::strerror(err) + ")");
      return errnoError(std::string("VIDIOC_S_CTRL ") + name, err);
    }
    return {};
  }

  Status negotiateExposure() {
    exposure_known_ = false;
    exposure_ns_ = period_ns_;  // unknown: the widest it can be
    if (!p_.exposure_us) {
      // Automatic exposure is left alone; the exposure window is then only
      // known to be at most one frame interval.
      v4l2_control mode{V4L2_CID_EXPOSURE_AUTO, 0}, abs{V4L2_CID_EXPOSURE_ABSOLUTE, 0};
      if (io_->ioctl(fd_, VIDIOC_G_CTRL, &mode) == 0 && mode.value == V4L2_EXPOSURE_MANUAL &&
          io_->ioctl(fd_, VIDIOC_G_CTRL, &abs) == 0 && abs.value > 0) {
        exposure_ns_ = std::min(period_ns_, static_cast<TimeNs>(abs.value) * 100 * kMicrosecond);
        exposure_known_ = true;
      }
      updateModelTiming();
      return {};
    }
    if (Status st = setControl(V4L2_CID_EXPOSURE_AUTO, V4L2_EXPOSURE_MANUAL,
                               "V4L2_CID_EXPOSURE_AUTO (manual)");
        !st)
      return st;
    v4l2_queryctrl q{};
    q.id = V4L2_CID_EXPOSURE_ABSOLUTE;
    if (io_->ioctl(fd_, VIDIOC_QUERYCTRL, &q) < 0 || (q.flags & V4L2_CTRL_FLAG_DISABLED))
      return deviceError(id_, "exposure_unsupported",
                         id_ + ": " + p_.device +
                             " has no V4L2_CID_EXPOSURE_ABSOLUTE control (params.exposure_us)");
    // The control's unit is 100 us.
    const auto asked = static_cast<std::int32_t>(std::lround(*p_.exposure_us / 100.0));
    if (asked < q.minimum || asked > q.maximum)
      return deviceError(id_, "exposure_rejected",
                         id_ + ": exposure_us " + fmtNumber(*p_.exposure_us) + " is outside " +
                             p_.device + "'s range " + std::to_string(q.minimum * 100) + ".." +
                             std::to_string(q.maximum * 100) + " us");
    if (Status st = setControl(V4L2_CID_EXPOSURE_ABSOLUTE, asked, "V4L2_CID_EXPOSURE_ABSOLUTE");
        !st)
      return st;
    v4l2_control back{V4L2_CID_EXPOSURE_ABSOLUTE, 0};
    if (io_->ioctl(fd_, VIDIOC_G_CTRL, &back) < 0)
      return errnoError("VIDIOC_G_CTRL exposure", errno);
    if (back.value != asked)
      return deviceError(id_, "exposure_rejected",
                         id_ + ": asked " + p_.device + " for exposure " +
                             std::to_string(asked * 100) + " us, the driver set " +
                             std::to_string(back.value * 100) + " us");
    const TimeNs x = static_cast<TimeNs>(back.value) * 100 * kMicrosecond;
    if (x > period_ns_)
      return deviceError(id_, "exposure_rejected",
                         id_ + ": exposure_us " + fmtNumber(*p_.exposure_us) +
                             " is longer than a frame at fps " + fmtNumber(fps_) +
                             " (a UVC camera would lower its frame rate)");
    exposure_ns_ = x;
    exposure_known_ = true;
    updateModelTiming();
    return {};
  }

  // What the planner needs: for the next-exposure rule the exposure may start
  // up to a frame interval after the pulse; the frame reaches the host about
  // a frame interval after its exposure ends (USB transfer of a full frame).
  void updateModelTiming() {
    model_.trigger_to_exposure_ns = p_.rule == CaptureRule::NextExposure ? period_ns_ : 0;
    model_.exposure_ns = exposure_ns_;
    model_.readout_ns = period_ns_;
  }

  Status mapBuffers() {
    v4l2_requestbuffers rb{};
    rb.count = static_cast<__u32>(p_.buffers);
    rb.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    rb.memory = V4L2_MEMORY_MMAP;
    if (io_->ioctl(fd_, VIDIOC_REQBUFS, &rb) < 0) return errnoError("VIDIOC_REQBUFS", errno);
    if (rb.count < 2)
      return deviceError(id_, "buffers_rejected",
                         id_ + ": " + p_.device + " granted " + std::to_string(rb.count) + " of " +
                             std::to_string(p_.buffers) + " buffers; streaming needs at least 2");
    if (rb.count != static_cast<__u32>(p_.buffers))
      spdlog::info("v4l2 camera {}: {} granted {} of {} buffers", id_, p_.device, rb.count,
                   p_.buffers);
    for (__u32 i = 0; i < rb.count; ++i) {
      v4l2_buffer b{};
      b.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      b.memory = V4L2_MEMORY_MMAP;
      b.index = i;
      if (io_->ioctl(fd_, VIDIOC_QUERYBUF, &b) < 0) return errnoError("VIDIOC_QUERYBUF", errno);
      void* addr = io_->mmap(b.length, PROT_READ | PROT_WRITE, MAP_SHARED, fd_,
                             static_cast<off_t>(b.m.offset));
      if (addr == MAP_FAILED) return errnoError("mmap", errno);
      buffers_.push_back({addr, b.length});
    }
    return {};
  }

  void closeDevice() {
    if (fd_ < 0) return;
    for (const Mapped& m : buffers_) io_->munmap(m.addr, m.length);
    buffers_.clear();
    v4l2_requestbuffers rb{};  // frees the driver's buffers (fails harmlessly when gone)
    rb.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    rb.memory = V4L2_MEMORY_MMAP;
    io_->ioctl(fd_, VIDIOC_REQBUFS, &rb);
    io_->close(fd_);
    fd_ = -1;
  }

  Status queue(unsigned index) {
    v4l2_buffer b{};
    b.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    b.memory = V4L2_MEMORY_MMAP;
    b.index = index;
    if (io_->ioctl(fd_, VIDIOC_QBUF, &b) < 0) return errnoError("VIDIOC_QBUF", errno);
    return {};
  }

  std::size_t bytesPerPixel() const { return p_.fourcc == V4L2_PIX_FMT_GREY ? 1 : 2; }

  static std::string fmtNumber(double v) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%g", v);
    return buf;
  }

  // --- pulses (publishing thread) -------------------------------------------
  void onPulse(TimeNs t) {
    std::lock_guard<std::mutex> g(pulse_mutex_);
    if (disconnected_) {
      counters_.add("triggers_while_disconnected");
      return;
    }
    if (!accepting_) {
      counters_.add("triggers_while_stopped");
      return;
    }
    if (pulses_.size() >= kMaxPendingPulses) {
      counters_.add("pulses_overflow");
      return;
    }
    pulses_.insert(std::upper_bound(pulses_.begin(), pulses_.end(), t), t);
    counters_.add("triggers_accepted");
  }

  // The software-capture rule (docs/backends/v4l2.md). A frame with exposure
  // [E, E + X) is the one for pulse T when its anchor A (E for next_exposure,
  // E + X for containing_exposure) is the first at or after T and no more
  // than 1.5 frame intervals later. Returns the claimed pulse.
  std::optional<TimeNs> claimPulse(TimeNs exposure_start) {
    const bool next = p_.rule == CaptureRule::NextExposure;
    const TimeNs anchor = next ? exposure_start : exposure_start + exposure_ns_;
    const TimeNs reach = period_ns_ + period_ns_ / 2;
    auto claims = [&](TimeNs t) { return next ? t <= anchor : t < anchor; };
    std::lock_guard<std::mutex> g(pulse_mutex_);
    while (!pulses_.empty() && anchor - pulses_.front() > reach) {
      counters_.add("pulses_missed");  // the frame for it never came (driver drop, DQBUF error)
      pulses_.pop_front();
    }
    if (pulses_.empty() || !claims(pulses_.front())) return std::nullopt;
    const TimeNs claimed = pulses_.front();
    pulses_.pop_front();
    while (!pulses_.empty() && claims(pulses_.front())) {
      counters_.add("triggers_ignored");  // a second pulse before the same exposure
      pulses_.pop_front();
    }
    return claimed;
  }

  // Pulses no frame can claim any more (no frames for a long time).
  void expirePulses(TimeNs t) {
    std::lock_guard<std::mutex> g(pulse_mutex_);
    while (!pulses_.empty() && t - pulses_.front() > p_.frame_timeout_ns + 2 * period_ns_) {
      counters_.add("pulses_timed_out");
      pulses_.pop_front();
    }
  }

  // --- acquisition thread -----------------------------------------------------
  void run() {
    TimeNs last_frame = now();
    TimeNs first_error = 0;
    int consecutive_errors = 0;
    while (!stopping_) {
      pollfd pfd{fd_, POLLIN, 0};
      const int r = io_->poll(&pfd, 1, kPollSliceMs);
      const TimeNs t = now();
      if (r < 0) {
        if (errno == EINTR) continue;
        counters_.add("poll_errors");
        backoff(++consecutive_errors);
        continue;
      }
      if (r == 0) {
        expirePulses(t);
        if (t - last_frame > p_.frame_timeout_ns) {
          counters_.add("frame_timeouts");
          spdlog::warn("v4l2 camera {}: no frame from {} for {} ms", id_, p_.device,
                       nsToMs(p_.frame_timeout_ns));
          last_frame = t;
        }
        continue;
      }
      v4l2_buffer b{};
      b.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      b.memory = V4L2_MEMORY_MMAP;
      if (io_->ioctl(fd_, VIDIOC_DQBUF, &b) < 0) {
        const int err = errno;
        if (err == EAGAIN) {  // woken, but the buffer was not ready after all
          counters_.add("dqbuf_eagain");
          continue;
        }
        if (isLinkLost(err)) {
          linkLost("VIDIOC_DQBUF");
          return;
        }
        counters_.add("dqbuf_errors");
        // uvcvideo errors its queue (EIO) before the node goes: ask the node.
        v4l2_capability cap{};
        if (io_->ioctl(fd_, VIDIOC_QUERYCAP, &cap) < 0 && isLinkLost(errno)) {
          linkLost("VIDIOC_DQBUF failed, then VIDIOC_QUERYCAP");
          return;
        }
        // EIO and the like: the driver lost a frame, or its queue is in error
        // (vb2 keeps failing until STREAMOFF): restart the stream if it persists.
        if (consecutive_errors == 0) {
          spdlog::warn("v4l2 camera {}: VIDIOC_DQBUF failed: {}", id_, std::strerror(err));
          first_error = t;
        } else if (t - first_error > p_.frame_timeout_ns) {
          if (!restartStream()) return;
          first_error = t;
        }
        backoff(++consecutive_errors);
        continue;
      }
      consecutive_errors = 0;
      last_frame = t;
      if (!handle(b, t)) return;
    }
  }

  // STREAMOFF, queue every buffer, STREAMON: clears a vb2 queue error
  // (stream_restarts counts those that worked). False
  // when the device is gone.
  bool restartStream() {
    held_.reset();
    spdlog::warn("v4l2 camera {}: DQBUF keeps failing on {}; restarting the stream", id_,
                 p_.device);
    int type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    bool ok = io_->ioctl(fd_, VIDIOC_STREAMOFF, &type) == 0;
    for (std::size_t i = 0; ok && i < buffers_.size(); ++i) {
      v4l2_buffer b{};
      b.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      b.memory = V4L2_MEMORY_MMAP;
      b.index = static_cast<__u32>(i);
      ok = io_->ioctl(fd_, VIDIOC_QBUF, &b) == 0;
    }
    ok = ok && io_->ioctl(fd_, VIDIOC_STREAMON, &type) == 0;
    if (ok) {
      counters_.add("stream_restarts");
      have_sequence_ = false;  // the driver counts from 0 again
      sequence_base_ = next_sequence_;
      return true;
    }
    if (isLinkLost(errno)) {
      linkLost("restarting the stream");
      return false;
    }
    counters_.add("stream_restart_failures");
    return true;
  }

  void backoff(int n) {
    std::this_thread::sleep_for(std::chrono::milliseconds(std::min(n, kMaxErrorBackoffMs)));
  }

  void linkLost(const char* op) {
    disconnected_ = true;
    counters_.add("disconnects");
    spdlog::warn("v4l2 camera {}: {} is gone ({})", id_, p_.device, op);
    std::lock_guard<std::mutex> g(pulse_mutex_);
    if (!pulses_.empty()) counters_.add("frames_lost_disconnected", pulses_.size());
    pulses_.clear();
  }

  // Start of exposure on the host monotonic clock.
  TimeNs exposureStart(const v4l2_buffer& b, TimeNs dequeued) {
    const std::uint32_t clock = b.flags & V4L2_BUF_FLAG_TIMESTAMP_MASK;
    const bool soe = (b.flags & V4L2_BUF_FLAG_TSTAMP_SRC_MASK) == V4L2_BUF_FLAG_TSTAMP_SRC_SOE;
    std::string note;
    TimeNs e = 0;
    if (clock == V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC) {
      const TimeNs ts = static_cast<TimeNs>(b.timestamp.tv_sec) * kSecond +
                        static_cast<TimeNs>(b.timestamp.tv_usec) * kMicrosecond;
      if (soe) {
        e = ts;
        note = "driver, monotonic, start of exposure";
      } else {
        e = ts - exposure_ns_ - period_ns_;
        note =
            "driver, monotonic, end of frame: start of exposure = timestamp - exposure - one frame "
            "interval";
      }
    } else {
      // Not on our clock: mapped from the dequeue time, an estimate.
      e = dequeued - exposure_ns_ - period_ns_;
      counters_.add("frames_timestamp_mapped");
      note =
          "mapped: the driver's timestamps are not monotonic, so start of exposure = dequeue time "
          "- exposure - "
          "one frame interval (an estimate)";
    }
    std::lock_guard<std::mutex> g(note_mutex_);
    if (timestamp_note_ != note) timestamp_note_ = note;
    return e;
  }

  // One dequeued buffer; false when the device is gone. A frame no pulse
  // claims is held (out of the driver's rotation) until the next frame
  // arrives, so a pulse published a little late (its thread preempted
  // between fire() and publish) still gets the exposure that follows it.
  bool handle(const v4l2_buffer& b, TimeNs dequeued) {
    counters_.add("frames_dequeued");
    if (have_sequence_ && b.sequence > last_sequence_ + 1)
      counters_.add("frames_dropped_driver", b.sequence - last_sequence_ - 1);
    if (!have_sequence_) first_driver_sequence_ = b.sequence;
    last_sequence_ = b.sequence;
    have_sequence_ = true;
    // Frame.sequence counts every exposure of this camera, across starts
    // (the driver counts from 0 at each STREAMON).
    const std::uint64_t sequence = sequence_base_ + (b.sequence - first_driver_sequence_);
    next_sequence_ = sequence + 1;
    if (b.index >= buffers_.size()) {
      counters_.add("dqbuf_errors");
      return true;
    }
    if (held_) {
      const Held h = *held_;
      held_.reset();
      if (claimPulse(h.exposure_start)) {
        counters_.add("pulses_late");
        if (!deliver(h.buffer, h.exposure_start, h.sequence)) return false;
      } else {
        counters_.add("frames_unclaimed");  // free-running frame no pulse asked for
        if (!requeue(h.buffer.index)) return false;
      }
    }
    const TimeNs e = exposureStart(b, dequeued);
    if (claimPulse(e)) return deliver(b, e, sequence);
    if (buffers_.size() >= 3) {  // keep at least two in the driver's rotation
      held_ = Held{b, e, sequence};
      return true;
    }
    counters_.add("frames_unclaimed");
    return requeue(b.index);
  }

  // Converts a claimed frame into a pool buffer, gives the V4L2 buffer back,
  // then calls the sink. False when the device is gone.
  bool deliver(const v4l2_buffer& b, TimeNs e, std::uint64_t sequence) {
    std::optional<Frame> frame;
    PooledBuffer buf = pool_->tryAcquire();
    if (!buf) {
      counters_.add("frames_dropped_no_buffer");
    } else {
      Frame f;
      f.camera = id_;
      f.sequence = sequence;
      f.timestamp_ns = e;
      f.width = model_.calibration.width;
      f.height = model_.calibration.height;
      f.bit_depth = p_.bit_depth;
      const bool complete = convert(b, reinterpret_cast<std::uint16_t*>(buf.data()));
      if (!complete) counters_.add("frames_short");
      if (b.flags & V4L2_BUF_FLAG_ERROR) counters_.add("frames_flagged_error");
      f.status =
          complete && !(b.flags & V4L2_BUF_FLAG_ERROR) ? FrameStatus::Ok : FrameStatus::Corrupt;
      f.pixels = std::move(buf);
      frame = std::move(f);
    }
    // Back to the driver before the sink runs, so the stream never starves on a slow sink.
    const bool alive = requeue(b.index);
    if (frame) {
      frame->delivered_ns = now();
      if (sink_) sink_(std::move(*frame));
    }
    return alive;
  }

  bool requeue(unsigned index) {
    v4l2_buffer q{};
    q.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    q.memory = V4L2_MEMORY_MMAP;
    q.index = index;
    if (io_->ioctl(fd_, VIDIOC_QBUF, &q) == 0) return true;
    if (isLinkLost(errno)) {
      linkLost("VIDIOC_QBUF");
      return false;
    }
    counters_.add("qbuf_errors");  // this buffer leaves the rotation
    return true;
  }

  // Luma to uint16 host order; false when the driver filled less than a frame
  // (the missing rows are zero).
  bool convert(const v4l2_buffer& b, std::uint16_t* out) const {
    const auto* src = static_cast<const std::uint8_t*>(buffers_[b.index].addr);
    const std::size_t w = static_cast<std::size_t>(model_.calibration.width);
    const std::size_t h = static_cast<std::size_t>(model_.calibration.height);
    const std::size_t used = std::min<std::size_t>(b.bytesused, buffers_[b.index].length);
    const std::size_t line = w * bytesPerPixel();
    const std::size_t rows = used >= line ? std::min(h, (used - line) / bytes_per_line_ + 1) : 0;
    const int shift = 16 - p_.bit_depth;
    for (std::size_t y = 0; y < rows; ++y) {
      const std::uint8_t* s = src + y * bytes_per_line_;
      std::uint16_t* d = out + y * w;
      switch (p_.fourcc) {
        case V4L2_PIX_FMT_GREY:
          for (std::size_t x = 0; x < w; ++x) d[x] = s[x];
          break;
        case V4L2_PIX_FMT_YUYV:  // Y0 U Y1 V: luma at even bytes
          for (std::size_t x = 0; x < w; ++x) d[x] = s[2 * x];
          break;
        default:  // Y16: little-endian, left-justified when the sensor has fewer bits
          for (std::size_t x = 0; x < w; ++x)
            d[x] = static_cast<std::uint16_t>((s[2 * x] | (s[2 * x + 1] << 8)) >> shift);
          break;
      }
    }
    if (rows < h) std::memset(out + rows * w, 0, (h - rows) * w * sizeof(std::uint16_t));
    return rows == h;
  }

  const std::string id_;
  const V4l2Params p_;
  std::shared_ptr<V4l2Io> io_;
  PulseBus* bus_;
  int bus_token_ = 0;
  CameraModel model_;
  Counters counters_;

  // Negotiated (control calls only, or before the thread starts).
  int fd_ = -1;
  std::vector<Mapped> buffers_;
  std::string driver_, card_, bus_info_, resolved_;
  std::size_t bytes_per_line_ = 0;
  double fps_ = 0;
  TimeNs period_ns_ = 0;
  TimeNs exposure_ns_ = 0;
  bool exposure_known_ = false;
  std::atomic<bool> disconnected_{false};
  FrameSink resume_sink_;  // streaming when the link was lost: restarted by recover()
  std::shared_ptr<BufferPool> resume_pool_;

  // Acquisition.
  std::thread thread_;
  std::atomic<bool> stopping_{false};
  FrameSink sink_;
  std::shared_ptr<BufferPool> pool_;
  bool have_sequence_ = false;
  std::uint32_t last_sequence_ = 0;
  std::uint32_t first_driver_sequence_ = 0;
  std::uint64_t sequence_base_ = 0, next_sequence_ = 0;
  struct Held {
    v4l2_buffer buffer;
    TimeNs exposure_start;
    std::uint64_t sequence;
  };
  std::optional<Held> held_;  // the last unclaimed frame, see handle()
  mutable std::mutex note_mutex_;
  std::string timestamp_note_ = "none yet (no frame dequeued)";

  // Pulses waiting for their frame, sorted, bounded by kMaxPendingPulses.
  std::mutex pulse_mutex_;
  std::deque<TimeNs> pulses_;
  bool accepting_ = false;
};

// A trigger with no wire: stamps the host clock and tells the v4l2 cameras.
class SoftwarePulseTrigger final : public TriggerBackend {
 public:
  explicit SoftwarePulseTrigger(PulseBus* bus) : bus_(bus) {}
  Status open() override { return {}; }
  void close() override {}
  nlohmann::json info() const override {
    return {{"model", "software pulse for v4l2 software capture"},
            {"trigger", "host clock, no wire"}};
  }
  nlohmann::json counters() const override { return counters_.toJson(); }
  Result<TimeNs> fire() override {
    const TimeNs t = now();
    bus_->publish(t);
    counters_.add("pulses");
    return t;
  }

 private:
  PulseBus* bus_;
  Counters counters_;
};

}  // namespace

}  // namespace v4l2

void registerV4l2Backends(BackendRegistry& registry) {
  registerV4l2Backends(registry, v4l2::V4l2Options{});
}

void registerV4l2Backends(BackendRegistry& registry, v4l2::V4l2Options options) {
  using namespace v4l2;
  std::shared_ptr<V4l2Io> io = options.io ? options.io : systemV4l2Io();
  PulseBus* bus = options.pulses ? options.pulses : &defaultPulseBus();
  registry.addCamera("v4l2",
                     [io, bus](const DeviceConfig& c) -> Result<std::unique_ptr<CameraBackend>> {
                       auto p = parseV4l2Params(c);
                       if (!p) return std::move(p).error();
                       return std::unique_ptr<CameraBackend>(
                           std::make_unique<V4l2Camera>(c, std::move(p).value(), io, bus));
                     });
  registry.addTrigger(
      "v4l2_software", [bus](const DeviceConfig& c) -> Result<std::unique_ptr<TriggerBackend>> {
        if (Status st = checkKnownParams(c, {}); !st) return std::move(st).error();  // it takes none
        return std::unique_ptr<TriggerBackend>(std::make_unique<SoftwarePulseTrigger>(bus));
      });
}

}  // namespace polarig::drivers
