#include "polarig/sim/gige/fake_gige_camera.h"

#include <arpa/inet.h>
#include <arv.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstring>
#include <deque>
#include <mutex>
#include <optional>
#include <thread>

#include <spdlog/spdlog.h>

#include "polarig/drivers/buffer_pool.h"
#include "polarig/sim/devices.h"

namespace polarig::sim::gige {
namespace {

// How long a poked frame may take to be picked up by the fake camera's
// thread before we nudge it with a GVCP packet (measured: without the nudge
// the fake often sleeps up to 100 ms; 1 ms keeps pulse-to-frame near the
// sim's own exposure + readout), and before we give up on it.
constexpr TimeNs kNudgeAfter = 1 * kMillisecond;
constexpr TimeNs kEmitDeadline = 250 * kMillisecond;
constexpr guint32 kTriggerSourceSoftware = 1;  // arv-fake-camera.xml: Line0 = 0, Software = 1

TimeNs realtimeMinusMonotonic() {
  timespec r{}, m{};
  clock_gettime(CLOCK_MONOTONIC, &m);
  clock_gettime(CLOCK_REALTIME, &r);
  return (static_cast<TimeNs>(r.tv_sec) - m.tv_sec) * kSecond + (r.tv_nsec - m.tv_nsec);
}

}  // namespace

struct FakeGigeCamera::Impl {
  std::shared_ptr<World> world;
  FakeGigeOptions options;
  std::unique_ptr<drivers::CameraBackend> sim;
  drivers::CameraModel model;
  std::shared_ptr<drivers::BufferPool> pool;
  ArvGvFakeCamera* gv = nullptr;
  ArvFakeCamera* fake = nullptr;  // owned by gv
  drivers::Counters counters;
  int nudge_fd = -1;

  std::mutex mutex;
  std::condition_variable cv;
  std::deque<drivers::Frame> queue;  // rendered, waiting for the emitter
  std::optional<drivers::Frame> current;  // poked, waiting for the fill callback
  bool current_taken = false;
  std::optional<guint32> restore_source;  // a Line source switched to Software for one frame
  bool stopping = false;
  std::thread emitter;

  guint32 reg(guint32 address) {
    guint32 v = 0;
    arv_fake_camera_read_register(fake, address, &v);
    return v;
  }
  void setReg(guint32 address, guint32 v) { arv_fake_camera_write_register(fake, address, v); }

  // On the sim camera's acquisition thread.
  void onRendered(drivers::Frame&& f) {
    counters.add("rendered");
    std::lock_guard<std::mutex> g(mutex);
    if (queue.size() >= options.queue_frames) {
      counters.add("frames_dropped_queue_full");
      return;
    }
    queue.push_back(std::move(f));
    cv.notify_all();
  }

  bool streaming() {
    return arv_fake_camera_get_control_channel_privilege(fake) != 0 &&
           arv_fake_camera_get_acquisition_status(fake) != 0;
  }

  // A GVCP READREG of a bootstrap register from our own socket: any packet
  // wakes the fake camera's poll loop (the 100 ms wait trap).
  void nudge() {
    if (nudge_fd < 0) return;
    const std::uint8_t packet[12] = {0x42, 0x00, 0x00, 0x80, 0x00, 0x04, 0x00, 0x01, 0x00, 0x00, 0x09, 0x38};
    sockaddr_in to{};
    to.sin_family = AF_INET;
    to.sin_port = htons(3956);
    inet_pton(AF_INET, options.address.c_str(), &to.sin_addr);
    ::sendto(nudge_fd, packet, sizeof packet, MSG_DONTWAIT, reinterpret_cast<sockaddr*>(&to), sizeof to);
    counters.add("gvcp_wakes");
  }

  void restoreSourceLocked() {
    if (restore_source) setReg(ARV_FAKE_CAMERA_REGISTER_TRIGGER_SOURCE, *restore_source);
    restore_source.reset();
  }

  // The emitter thread: one rendered frame at a time becomes one GVSP frame.
  void emit() {
    std::unique_lock<std::mutex> lk(mutex);
    while (!stopping) {
      if (queue.empty()) {
        cv.wait(lk, [&] { return stopping || !queue.empty(); });
        continue;
      }
      drivers::Frame f = std::move(queue.front());
      queue.pop_front();
      if (!streaming()) {
        counters.add("frames_not_streaming");
        continue;
      }
      current = std::move(f);
      current_taken = false;
      const bool triggered = reg(ARV_FAKE_CAMERA_REGISTER_TRIGGER_MODE) == 1;
      if (triggered) {
        const guint32 source = reg(ARV_FAKE_CAMERA_REGISTER_TRIGGER_SOURCE);
        // The fake camera emits on a trigger only with source Software; a
        // Line source gets the pulse it would have had from the wire.
        if (source != kTriggerSourceSoftware) {
          restore_source = source;
          setReg(ARV_FAKE_CAMERA_REGISTER_TRIGGER_SOURCE, kTriggerSourceSoftware);
        }
        setReg(ARV_FAKE_CAMERA_REGISTER_TRIGGER_SOFTWARE, 1);
      }
      const TimeNs t0 = SteadyClock::instance().now();
      bool nudged = false;
      while (!current_taken && !stopping) {
        const TimeNs now = SteadyClock::instance().now();
        if (now - t0 >= kEmitDeadline) break;
        if (!nudged && now - t0 >= kNudgeAfter) {
          nudged = true;
          lk.unlock();
          nudge();
          lk.lock();
          continue;
        }
        const TimeNs until = nudged ? t0 + kEmitDeadline : t0 + kNudgeAfter;
        cv.wait_for(lk, std::chrono::nanoseconds(until - now), [&] { return current_taken || stopping; });
      }
      if (!current_taken) {
        counters.add("frames_emit_timeout");
        if (triggered && reg(ARV_FAKE_CAMERA_REGISTER_TRIGGER_SOFTWARE) == 1)
          setReg(ARV_FAKE_CAMERA_REGISTER_TRIGGER_SOFTWARE, 0);
        restoreSourceLocked();
      }
      current.reset();
    }
  }

  static void fillCallback(ArvBuffer* buffer, void* data, guint32, guint32, ArvPixelFormat format) {
    static_cast<Impl*>(data)->fill(buffer, format);
  }

  // On the fake camera's thread, inside arv_fake_camera_fill_buffer.
  void fill(ArvBuffer* buffer, ArvPixelFormat format) {
    // arv_buffer_get_data reports the received size, 0 inside a custom fill;
    // the fake camera allocated the buffer with arv_fake_camera_get_payload.
    const std::size_t size = arv_fake_camera_get_payload(fake);
    auto* out = static_cast<std::uint8_t*>(const_cast<void*>(arv_buffer_get_data(buffer, nullptr)));
    std::lock_guard<std::mutex> g(mutex);
    restoreSourceLocked();
    if (!current || current_taken) {
      if (out) std::memset(out, 0, size);
      counters.add("frames_unrendered");
      return;
    }
    const drivers::Frame& f = *current;
    current_taken = true;
    cv.notify_all();
    const auto w = static_cast<int>(reg(ARV_FAKE_CAMERA_REGISTER_WIDTH));
    const auto h = static_cast<int>(reg(ARV_FAKE_CAMERA_REGISTER_HEIGHT));
    const std::size_t n = static_cast<std::size_t>(f.width) * static_cast<std::size_t>(f.height);
    const bool eight = format == ARV_PIXEL_FORMAT_MONO_8;
    const bool sixteen = format == ARV_PIXEL_FORMAT_MONO_16 || format == ARV_PIXEL_FORMAT_MONO_12;
    if (!out || w != f.width || h != f.height || (!eight && !sixteen) || size < n * (eight ? 1 : 2)) {
      if (out) std::memset(out, 0, size);
      counters.add("frames_size_mismatch");
      return;
    }
    const auto* px = reinterpret_cast<const std::uint16_t*>(f.pixels.data());
    if (eight) {
      const int shift = std::max(0, f.bit_depth - 8);
      for (std::size_t i = 0; i < n; ++i) out[i] = static_cast<std::uint8_t>(std::min(255, px[i] >> shift));
    } else {
      const int limit = format == ARV_PIXEL_FORMAT_MONO_12 ? 4095 : 65535;
      for (std::size_t i = 0; i < n; ++i) {
        const int v = std::min<int>(limit, px[i]);
        out[2 * i] = static_cast<std::uint8_t>(v & 0xff);  // GVSP: little-endian
        out[2 * i + 1] = static_cast<std::uint8_t>(v >> 8);
      }
    }
    // The camera clock of the fake is CLOCK_REALTIME: exposure start on it.
    arv_buffer_set_timestamp(buffer, static_cast<guint64>(f.timestamp_ns + realtimeMinusMonotonic()));
    counters.add("emitted");
  }

  void shutdown() {
    {
      std::lock_guard<std::mutex> g(mutex);
      stopping = true;
    }
    cv.notify_all();
    if (emitter.joinable()) emitter.join();
    if (gv) g_object_unref(gv);  // joins the fake camera's thread
    gv = nullptr;
    fake = nullptr;
    if (sim) {
      sim->stop();
      sim->close();
    }
    if (nudge_fd >= 0) ::close(nudge_fd);
    nudge_fd = -1;
  }
};

FakeGigeCamera::FakeGigeCamera(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
FakeGigeCamera::~FakeGigeCamera() { impl_->shutdown(); }

Result<std::unique_ptr<FakeGigeCamera>> FakeGigeCamera::create(std::shared_ptr<World> world,
                                                                FakeGigeOptions options) {
  auto impl = std::make_unique<Impl>();
  Impl& m = *impl;
  m.world = std::move(world);
  m.options = std::move(options);
  const std::string who = "sim gige " + m.options.address;
  if (m.options.queue_frames == 0) m.options.queue_frames = 1;
  auto sim = makeSimCamera(m.world, m.options.camera);
  if (!sim) return std::move(sim).error();
  m.sim = std::move(sim).value();
  m.model = m.sim->model();
  if (Status st = m.sim->open(); !st) return std::move(st).error();

  m.gv = arv_gv_fake_camera_new(m.options.address.c_str(), m.options.serial.c_str());
  if (!m.gv || !arv_gv_fake_camera_is_running(m.gv)) {
    if (m.gv) g_object_unref(m.gv);
    m.gv = nullptr;
    m.sim->close();
    return makeError(ErrorCode::Internal, "bind_failed",
                     who + ": cannot start a fake GigE Vision camera (address in use or not local)");
  }
  g_object_set(m.gv, "gvsp-lost-ratio", m.options.lost_packet_ratio, static_cast<char*>(nullptr));
  m.fake = arv_gv_fake_camera_get_fake_camera(m.gv);
  arv_fake_camera_set_trigger_frequency(m.fake, m.options.trigger_frequency_hz);
  const auto w = static_cast<guint32>(m.model.calibration.width);
  const auto h = static_cast<guint32>(m.model.calibration.height);
  if (w > m.reg(ARV_FAKE_CAMERA_REGISTER_SENSOR_WIDTH)) m.setReg(ARV_FAKE_CAMERA_REGISTER_SENSOR_WIDTH, w);
  if (h > m.reg(ARV_FAKE_CAMERA_REGISTER_SENSOR_HEIGHT)) m.setReg(ARV_FAKE_CAMERA_REGISTER_SENSOR_HEIGHT, h);
  m.setReg(ARV_FAKE_CAMERA_REGISTER_WIDTH, w);
  m.setReg(ARV_FAKE_CAMERA_REGISTER_HEIGHT, h);
  m.setReg(ARV_FAKE_CAMERA_REGISTER_PIXEL_FORMAT, ARV_PIXEL_FORMAT_MONO_16);
  arv_fake_camera_set_fill_pattern(m.fake, &Impl::fillCallback, &m);
  m.nudge_fd = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);

  // Room for the queue plus the frame being emitted plus the one rendering.
  m.pool = drivers::BufferPool::create(m.options.queue_frames + 2, m.model.frameBytes());
  Impl* raw = &m;
  if (Status st = m.sim->start([raw](drivers::Frame&& f) { raw->onRendered(std::move(f)); }, m.pool); !st) {
    m.shutdown();
    return std::move(st).error();
  }
  m.emitter = std::thread([raw] { raw->emit(); });
  return std::unique_ptr<FakeGigeCamera>(new FakeGigeCamera(std::move(impl)));
}

const std::string& FakeGigeCamera::address() const { return impl_->options.address; }
std::string FakeGigeCamera::deviceId() const { return "Aravis-Fake-" + impl_->options.serial; }
drivers::CameraModel FakeGigeCamera::model() const { return impl_->model; }
Status FakeGigeCamera::prepareTake(const drivers::TakeContext& ctx) { return impl_->sim->prepareTake(ctx); }

std::vector<drivers::Attachment> FakeGigeCamera::takeAttachments() { return impl_->sim->takeAttachments(); }

nlohmann::json FakeGigeCamera::counters() const {
  nlohmann::json j = impl_->counters.toJson();
  const nlohmann::json sim = impl_->sim->counters();  // items() of a temporary would dangle
  for (const auto& [k, v] : sim.items()) j["sim_" + k] = v;
  return j;
}

}  // namespace polarig::sim::gige
