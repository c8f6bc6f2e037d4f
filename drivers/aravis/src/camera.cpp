// The "aravis" camera back end (see docs/backends/aravis.md).
#include "polarig/drivers/aravis/camera.h"

#include "polarig/drivers/aravis/backends.h"

#include <arpa/inet.h>
#include <dirent.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <time.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <map>
#include <mutex>
#include <shared_mutex>
#include <thread>

#include <spdlog/spdlog.h>

#include "arv_util.h"
#include "gvcp_probe.h"

namespace polarig::drivers::aravis {
namespace {

constexpr guint64 kBootstrapHeartbeatTimeout = 0x0938;  // GigE Vision bootstrap register
constexpr TimeNs kPopSlice = 20 * kMillisecond;          // acquisition thread wakes this often at most
constexpr int kMaxWakeReads = 10;                        // per software trigger

TimeNs realtimeNow() {
  timespec ts{};
  clock_gettime(CLOCK_REALTIME, &ts);
  return static_cast<TimeNs>(ts.tv_sec) * kSecond + ts.tv_nsec;
}
TimeNs monoNow() { return SteadyClock::instance().now(); }

// CLOCK_REALTIME minus CLOCK_MONOTONIC, from a bracketed read (the narrowest of three).
TimeNs realtimeOffset() {
  TimeNs best_rtt = -1, offset = 0;
  for (int i = 0; i < 3; ++i) {
    const TimeNs m0 = monoNow();
    const TimeNs r = realtimeNow();
    const TimeNs m1 = monoNow();
    if (best_rtt < 0 || m1 - m0 < best_rtt) {
      best_rtt = m1 - m0;
      offset = r - (m0 + m1) / 2;
    }
  }
  return offset;
}

ArvPixelFormat pixelFormatCode(const std::string& name) {
  if (name == "Mono8") return ARV_PIXEL_FORMAT_MONO_8;
  if (name == "Mono12") return ARV_PIXEL_FORMAT_MONO_12;
  return ARV_PIXEL_FORMAT_MONO_16;
}

std::string bufferStatusName(ArvBufferStatus s) {
  switch (s) {
    case ARV_BUFFER_STATUS_SUCCESS: return "success";
    case ARV_BUFFER_STATUS_CLEARED: return "cleared";
    case ARV_BUFFER_STATUS_TIMEOUT: return "timeout";
    case ARV_BUFFER_STATUS_MISSING_PACKETS: return "missing_packets";
    case ARV_BUFFER_STATUS_WRONG_PACKET_ID: return "wrong_packet_id";
    case ARV_BUFFER_STATUS_SIZE_MISMATCH: return "size_mismatch";
    case ARV_BUFFER_STATUS_FILLING: return "filling";
    case ARV_BUFFER_STATUS_ABORTED: return "aborted";
    default: return "unknown";
  }
}

// The descriptor of this process's UDP socket bound to exactly `address`, or
// -1. Aravis 0.8 does not hand out its GVSP stream socket; this finds it.
int udpSocketBoundTo(const sockaddr_in& address) {
  DIR* dir = opendir("/proc/self/fd");
  if (!dir) return -1;
  int found = -1;
  while (const dirent* entry = readdir(dir)) {
    char* end = nullptr;
    const long fd = std::strtol(entry->d_name, &end, 10);
    if (end == entry->d_name || *end != '\0' || fd == dirfd(dir)) continue;
    int type = 0;
    socklen_t type_len = sizeof type;
    if (getsockopt(static_cast<int>(fd), SOL_SOCKET, SO_TYPE, &type, &type_len) != 0 ||
        type != SOCK_DGRAM)
      continue;
    sockaddr_in bound{};
    socklen_t bound_len = sizeof bound;
    if (getsockname(static_cast<int>(fd), reinterpret_cast<sockaddr*>(&bound), &bound_len) != 0 ||
        bound.sin_family != AF_INET)
      continue;
    if (bound.sin_port == address.sin_port && bound.sin_addr.s_addr == address.sin_addr.s_addr) {
      found = static_cast<int>(fd);
      break;
    }
  }
  closedir(dir);
  return found;
}

// Process-wide registry of open aravis cameras, for the trigger back ends.
std::mutex& registryMutex() {
  static std::mutex m;
  return m;
}
std::map<std::string, AravisCamera*>& registry() {
  static std::map<std::string, AravisCamera*> r;
  return r;
}

}  // namespace

struct AravisCamera::Impl {
  Impl(AravisCamera& self_, std::string id_, AravisCameraParams p, CameraCalibration cal)
      : self(self_), id(std::move(id_)), params(std::move(p)) {
    model.calibration = cal;
    model.pixel_format = params.pixel_format;
    model.bit_depth = params.bit_depth;
    model.black_level = params.has_black_level ? static_cast<int>(params.black_level) : 0;
    model.exposure_ns = static_cast<TimeNs>(params.exposure_us * 1000.0);
    model.trigger_to_exposure_ns = params.trigger_to_exposure_ns;
    model.readout_ns = params.readout_ns;
  }

  AravisCamera& self;
  const std::string id;
  const AravisCameraParams params;
  CameraModel model;
  Counters counters;

  // Handles. Replaced only with the unique lock held (open, close, recover)
  // and with the acquisition and watchdog threads stopped; used by other
  // threads under the shared lock.
  mutable std::shared_mutex handle_mutex;
  GRef<ArvCamera> camera;
  GRef<ArvStream> stream;
  ArvDevice* device = nullptr;  // owned by camera
  bool is_gv = false;
  gulong control_lost_handler = 0;
  std::size_t payload = 0;
  int socket_buffer_kernel_bytes = 0;  // SO_RCVBUF as the kernel reports it; 0: not set at open
  nlohmann::json info = nlohmann::json::object();
  std::map<std::string, std::uint64_t> stream_stats_closed;  // summed over earlier streams

  std::atomic<bool> lost{false};
  GvcpProbe probe_link;  // used by the watchdog thread, or by recover() with it stopped

  // Timestamp mapping: host_mono = camera_ns + latch_offset (latch), or
  // camera_ns - (realtime - mono) (host_realtime), or system timestamp.
  TimestampSource ts_live = TimestampSource::System;
  TimeNs system_shift_ns = 0;                       // added to "system" timestamps (trigger check)
  nlohmann::json trigger_check;                     // what the trigger check measured (info)
  TimeNs latch_offset_ns = 0;
  TimeNs latch_rtt_ns = 0;

  // Acquisition.
  std::mutex acq_mutex;   // serialises start/stop/recover of acquisition
  std::mutex sink_mutex;  // guards sink and pool (read by the acquisition thread)
  FrameSink sink;
  std::shared_ptr<BufferPool> pool;
  std::thread acq_thread;
  std::atomic<bool> acq_stop{false};
  bool acquiring = false;  // start() called and not stopped: recover() restarts it
  std::uint64_t sequence = 0;
  std::atomic<TimeNs> next_wake_ns{0};
  std::atomic<int> wakes_left{0};

  // Software trigger writes (beginSoftwareTrigger / awaitSoftwareTrigger).
  std::mutex trig_mutex;
  std::condition_variable trig_cv;
  std::thread trig_thread;
  bool trig_stop = false;
  std::uint64_t trig_requested = 0;  // writes asked for
  std::uint64_t trig_done = 0;       // writes finished (trig_result is the last one's)
  Result<TimeNs> trig_result = TimeNs{0};
  TimeNs trig_begun_ns = 0;

  // Active link checks from other threads (probeLink, a stuck trigger
  // write); the watchdog has its own probe.
  std::mutex check_mutex;
  GvcpProbe check_link;

  // Watchdog.
  std::mutex wd_mutex;
  std::condition_variable wd_cv;
  std::thread wd_thread;
  bool wd_stop = false;

  // --- connection --------------------------------------------------------
  static void onControlLost(ArvGvDevice*, gpointer data) {
    auto* impl = static_cast<Impl*>(data);
    impl->counters.add("control_lost");
    if (!impl->lost.exchange(true)) spdlog::warn("aravis camera {}: control lost (heartbeat)", impl->id);
  }

  Result<std::string> resolveDevice() const {
    if (!params.device.empty()) return params.device;
    std::lock_guard<std::mutex> discovery(aravisDiscoveryMutex());
    arv_update_device_list();
    const unsigned n = arv_get_n_devices();
    for (unsigned i = 0; i < n; ++i) {
      const char* serial = arv_get_device_serial_nbr(i);
      if (serial && params.serial == serial) return std::string(arv_get_device_id(i));
    }
    return deviceError(id, "not_found",
                       id + ": no camera with serial \"" + params.serial + "\" found (" + std::to_string(n) +
                           " camera(s) discovered)");
  }

  // Connects and applies the whole configuration, then reads it back.
  // Caller holds the unique handle lock.
  Status connect() {
    auto name = resolveDevice();
    if (!name) return std::move(name).error();
    // An IPv4 address is checked with our own short GVCP read first: Aravis
    // takes seconds to give up on an address where nothing answers.
    if (probe_link.setTarget(name.value()) && !probe_link.alive(params.probe_timeout_ms, params.probe_retries))
      return deviceError(id, "disconnected",
                         id + ": no GigE Vision device answers at " + name.value() + " (" +
                             std::to_string(params.probe_retries) + " reads, " +
                             std::to_string(params.probe_timeout_ms) + " ms each)");
    GErr err;
    {
      std::lock_guard<std::mutex> discovery(aravisDiscoveryMutex());
      camera = GRef<ArvCamera>(arv_camera_new(name.value().c_str(), err.out()));
    }
    if (!camera || err.failed()) {
      camera.reset();
      return deviceError(id, "disconnected",
                         id + ": cannot open camera \"" + name.value() + "\": " +
                             (err.failed() ? err.message() : std::string("not found")));
    }
    device = arv_camera_get_device(camera.get());
    is_gv = arv_camera_is_gv_device(camera.get());
    if (is_gv && !probe_link.hasTarget()) {
      // Opened by id or serial: probe the address Aravis found.
      GSocketAddress* sa = arv_gv_device_get_device_address(reinterpret_cast<ArvGvDevice*>(device));
      if (sa) {
        gchar* ip = g_inet_address_to_string(g_inet_socket_address_get_address(reinterpret_cast<GInetSocketAddress*>(sa)));
        if (ip) probe_link.setTarget(ip);
        g_free(ip);
      }
    }
    if (is_gv)
      control_lost_handler = g_signal_connect_data(device, "control-lost", reinterpret_cast<GCallback>(&onControlLost),
                                                   this, nullptr, GConnectFlags{});
    // Out-of-range values are errors, not silently clamped (Aravis's default).
    arv_camera_set_range_check_policy(camera.get(), ARV_RANGE_CHECK_POLICY_ENABLE);
    if (Status st = configure(); !st) return st;
    if (Status st = verify(); !st) return st;
    if (Status st = syncTimestamps(); !st) return st;
    if (Status st = checkSoftwareTrigger(); !st) return st;
    if (Status st = createStream(); !st) return st;
    lost = false;
    buildInfo(name.value());
    return {};
  }

  void disconnect() {
    stream.reset();
    if (camera && control_lost_handler != 0) g_signal_handler_disconnect(device, control_lost_handler);
    control_lost_handler = 0;
    camera.reset();
    device = nullptr;
  }

  Error featureError(const GErr& err, const std::string& feature, const char* param) const {
    Error e = err.toError(id, "cannot set " + feature);
    if (param && !err.linkLost()) {
      e = paramError(params.where + ".params." + param, "rejected_by_camera",
                     id + ": camera rejected params." + param + " (" + feature + "): " + err.message());
    }
    return e;
  }

  Status setString(const char* feature, const std::string& value, const char* param) {
    GErr err;
    arv_camera_set_string(camera.get(), feature, value.c_str(), err.out());
    if (err.failed()) return featureError(err, std::string(feature) + " = " + value, param);
    return {};
  }

  Status configure() {
    GErr err;
    ArvCamera* cam = camera.get();
    if (is_gv) {
      // The stream options must be set before the stream exists. As root,
      // Aravis would use a packet socket, slower on loopback; off always.
      arv_camera_gv_set_stream_options(cam, ARV_GV_STREAM_OPTION_PACKET_SOCKET_DISABLED);
      // Explicit packet size, never renegotiated behind our back.
      arv_camera_gv_set_packet_size_adjustment(cam, ARV_GV_PACKET_SIZE_ADJUSTMENT_NEVER);
      arv_camera_gv_set_packet_size(cam, params.packet_size, err.out());
      if (err.failed()) return featureError(err, "GevSCPSPacketSize", "packet_size");
      // Camera-side heartbeat timeout: how long the camera keeps our control
      // privilege without hearing from us (standard bootstrap register).
      arv_device_write_register(device, kBootstrapHeartbeatTimeout,
                                static_cast<guint32>(params.heartbeat_timeout_ms), err.out());
      if (err.failed()) return featureError(err, "GevHeartbeatTimeout", "heartbeat_timeout_ms");
    }
    arv_camera_stop_acquisition(cam, err.out());
    err.clear();  // a camera that was not acquiring may say so
    arv_camera_set_pixel_format(cam, pixelFormatCode(params.pixel_format), err.out());
    if (err.failed()) return featureError(err, "PixelFormat = " + params.pixel_format, "pixel_format");
    arv_camera_set_region(cam, params.offset_x, params.offset_y, model.calibration.width,
                          model.calibration.height, err.out());
    if (err.failed()) return featureError(err, "region", "offset_x");
    arv_camera_set_exposure_time(cam, params.exposure_us, err.out());
    if (err.failed()) return featureError(err, "ExposureTime", "exposure_ms");
    if (params.has_gain) {
      const bool has_gain = arv_camera_is_gain_available(cam, err.out());
      if (err.failed()) return featureError(err, "Gain", "gain");  // the link, not the feature
      if (!has_gain)
        return paramError(params.where + ".params.gain", "not_supported", id + ": params.gain given but the camera has no gain feature");
      arv_camera_set_gain(cam, params.gain, err.out());
      if (err.failed()) return featureError(err, "Gain", "gain");
    }
    if (params.has_black_level) {
      const bool has_black = arv_camera_is_black_level_available(cam, err.out());
      if (err.failed()) return featureError(err, "BlackLevel", "black_level");
      if (!has_black)
        return paramError(params.where + ".params.black_level", "not_supported",
                          id + ": params.black_level given but the camera has no BlackLevel feature");
      arv_camera_set_black_level(cam, params.black_level, err.out());
      if (err.failed()) return featureError(err, "BlackLevel", "black_level");
    }
    arv_camera_set_acquisition_mode(cam, ARV_ACQUISITION_MODE_CONTINUOUS, err.out());
    if (err.failed()) return featureError(err, "AcquisitionMode = Continuous", nullptr);
    // Only FrameStart may be triggered: other selectors (AcquisitionStart...) off.
    arv_camera_clear_triggers(cam, err.out());
    if (err.failed()) return featureError(err, "TriggerMode = Off (all selectors)", nullptr);
    if (Status st = setString("TriggerSelector", "FrameStart", "trigger"); !st) return st;
    if (params.trigger == TriggerMode::Action) {
      for (const char* f : {"ActionDeviceKey", "ActionGroupKey", "ActionGroupMask"})
        if (!arv_camera_is_feature_available(cam, f, nullptr))
          return paramError(params.where + ".params.trigger", "not_supported",
                            id + ": trigger \"action\" needs feature " + f + ", which this camera lacks");
      if (arv_camera_is_feature_available(cam, "ActionSelector", nullptr)) {
        arv_camera_set_integer(cam, "ActionSelector", 1, err.out());
        if (err.failed()) return featureError(err, "ActionSelector", "trigger");
      }
      const std::pair<const char*, std::uint32_t> keys[] = {{"ActionDeviceKey", params.action.device_key},
                                                             {"ActionGroupKey", params.action.group_key},
                                                             {"ActionGroupMask", params.action.group_mask}};
      for (const auto& [f, v] : keys) {
        arv_camera_set_integer(cam, f, v, err.out());
        if (err.failed()) return featureError(err, f, "device_key");
      }
    }
    if (Status st = setString("TriggerMode", "On", "trigger"); !st) return st;
    if (Status st = setString("TriggerSource", triggerSource(), "trigger_line"); !st) return st;
    if (!params.trigger_activation.empty())
      if (Status st = setString("TriggerActivation", params.trigger_activation, "trigger_activation"); !st)
        return st;
    return {};
  }

  std::string triggerSource() const {
    switch (params.trigger) {
      case TriggerMode::Software: return "Software";
      case TriggerMode::Line: return params.trigger_line;
      case TriggerMode::Action: return params.action_source;
    }
    return params.trigger_line;
  }

  Error readBackError(const std::string& what, const std::string& got, const std::string& want) const {
    return deviceError(id, "readback_mismatch",
                       id + ": read-back of " + what + " is " + got + ", expected " + want);
  }

  // Reads the configuration back: the camera must hold what we asked for.
  Status verify() {
    GErr err;
    ArvCamera* cam = camera.get();
    const char* fmt = arv_camera_get_pixel_format_as_string(cam, err.out());
    if (err.failed()) return err.toError(id, "cannot read PixelFormat");
    if (!fmt || params.pixel_format != fmt)
      return readBackError("PixelFormat", fmt ? fmt : "(none)", params.pixel_format);
    gint x = 0, y = 0, w = 0, h = 0;
    arv_camera_get_region(cam, &x, &y, &w, &h, err.out());
    if (err.failed()) return err.toError(id, "cannot read the region");
    if (x != params.offset_x || y != params.offset_y || w != model.calibration.width || h != model.calibration.height)
      return readBackError("region", std::to_string(w) + "x" + std::to_string(h) + "+" + std::to_string(x) + "+" +
                                         std::to_string(y),
                           std::to_string(model.calibration.width) + "x" + std::to_string(model.calibration.height) +
                               "+" + std::to_string(params.offset_x) + "+" + std::to_string(params.offset_y));
    const double exposure = arv_camera_get_exposure_time(cam, err.out());
    if (err.failed()) return err.toError(id, "cannot read ExposureTime");
    // Cameras quantise exposure to their line time: 1 % or 1 us.
    if (std::fabs(exposure - params.exposure_us) > std::max(1.0, 0.01 * params.exposure_us))
      return readBackError("ExposureTime", std::to_string(exposure) + " us", std::to_string(params.exposure_us) + " us");
    if (params.has_gain) {
      const double g = arv_camera_get_gain(cam, err.out());
      if (err.failed()) return err.toError(id, "cannot read Gain");
      if (std::fabs(g - params.gain) > std::max(0.01, 0.01 * std::fabs(params.gain)))
        return readBackError("Gain", std::to_string(g), std::to_string(params.gain));
    }
    if (params.has_black_level) {
      const double b = arv_camera_get_black_level(cam, err.out());
      if (err.failed()) return err.toError(id, "cannot read BlackLevel");
      if (std::fabs(b - params.black_level) > 0.5)
        return readBackError("BlackLevel", std::to_string(b), std::to_string(params.black_level));
    }
    const std::pair<const char*, std::string> strings[] = {
        {"TriggerSelector", "FrameStart"}, {"TriggerMode", "On"}, {"TriggerSource", triggerSource()}};
    for (const auto& [f, want] : strings) {
      const char* got = arv_camera_get_string(cam, f, err.out());
      if (err.failed()) return err.toError(id, std::string("cannot read ") + f);
      if (!got || want != got) return readBackError(f, got ? got : "(none)", want);
    }
    if (is_gv) {
      const guint ps = arv_camera_gv_get_packet_size(cam, err.out());
      if (err.failed()) return err.toError(id, "cannot read GevSCPSPacketSize");
      if (static_cast<int>(ps) != params.packet_size)
        return readBackError("GevSCPSPacketSize", std::to_string(ps), std::to_string(params.packet_size));
    }
    return {};
  }

  // Latches the camera clock against the host's, keeping the narrowest of
  // several bracketed tries; falls back as the params allow.
  Status syncTimestamps() {
    ArvCamera* cam = camera.get();
    const bool want_latch = params.timestamp == TimestampSource::Auto || params.timestamp == TimestampSource::Latch;
    ts_live = params.timestamp == TimestampSource::HostRealtime ? TimestampSource::HostRealtime
                                                                : TimestampSource::System;
    if (!want_latch) return {};
    // SFNC 2.x (ns) or the GigE Vision 1.x names (ticks at GevTimestampTickFrequency).
    const char* latch = nullptr;
    const char* value = nullptr;
    double ns_per_tick = 1.0;
    if (arv_camera_is_feature_available(cam, "TimestampLatch", nullptr) &&
        arv_camera_is_feature_available(cam, "TimestampLatchValue", nullptr)) {
      latch = "TimestampLatch";
      value = "TimestampLatchValue";
    } else if (arv_camera_is_feature_available(cam, "GevTimestampControlLatch", nullptr) &&
               arv_camera_is_feature_available(cam, "GevTimestampValue", nullptr) && is_gv) {
      latch = "GevTimestampControlLatch";
      value = "GevTimestampValue";
      GErr err;
      const guint64 f = arv_gv_device_get_timestamp_tick_frequency(reinterpret_cast<ArvGvDevice*>(device), err.out());
      if (err.failed() || f == 0) latch = nullptr;
      else ns_per_tick = 1e9 / static_cast<double>(f);
    }
    if (!latch) {
      if (params.timestamp == TimestampSource::Latch)
        return paramError(params.where + ".params.timestamp", "not_supported",
                          id + ": params.timestamp is \"latch\" but the camera has no timestamp latch");
      return {};
    }
    TimeNs best_rtt = -1;
    for (int i = 0; i < params.latch_tries; ++i) {
      GErr err;
      const TimeNs h0 = monoNow();
      arv_camera_execute_command(cam, latch, err.out());
      const TimeNs h1 = monoNow();
      if (err.failed()) return err.toError(id, std::string("cannot execute ") + latch);
      const gint64 v = arv_camera_get_integer(cam, value, err.out());
      if (err.failed()) return err.toError(id, std::string("cannot read ") + value);
      const TimeNs cam_ns = static_cast<TimeNs>(static_cast<double>(v) * ns_per_tick);
      if (best_rtt < 0 || h1 - h0 < best_rtt) {
        best_rtt = h1 - h0;
        latch_offset_ns = (h0 + h1) / 2 - cam_ns;
      }
    }
    latch_rtt_ns = best_rtt;
    ts_live = TimestampSource::Latch;
    counters.add("timestamp_latches");
    return {};
  }

  Status createStream() {
    GErr err;
    stream = GRef<ArvStream>(arv_camera_create_stream(camera.get(), nullptr, nullptr, err.out()));
    if (!stream || err.failed()) {
      stream.reset();
      return err.toError(id, "cannot create the stream");
    }
    if (is_gv) {
      setStreamOptions(stream.get());
      applySocketBufferNow();
    }
    payload = arv_camera_get_payload(camera.get(), err.out());
    if (err.failed()) return err.toError(id, "cannot read PayloadSize");
    for (int i = 0; i < params.stream_buffers; ++i)
      arv_stream_push_buffer(stream.get(), arv_buffer_new_allocate(payload));
    return {};
  }

  void setStreamOptions(ArvStream* s) const {
      g_object_set(s, "socket-buffer", static_cast<int>(ARV_GV_STREAM_SOCKET_BUFFER_FIXED),
                   "socket-buffer-size", static_cast<gint>(params.socket_buffer_bytes), "packet-resend",
                   static_cast<int>(params.packet_resend ? ARV_GV_STREAM_PACKET_RESEND_ALWAYS
                                                         : ARV_GV_STREAM_PACKET_RESEND_NEVER),
                   "packet-timeout", static_cast<guint>(params.packet_timeout_ms * 1000), "frame-retention",
                   static_cast<guint>(params.frame_retention_ms * 1000), static_cast<char*>(nullptr));
  }

  // Software trigger: the back end can fire the camera itself, so it is
  // measured at every connect with trigger_check_frames triggers, each waited
  // for, on a stream of its own (its frames reach no sink and no counter but
  // trigger_check_frames). A camera that exposes on none fails the open
  // (`no_exposure`). `auto` timestamps without a latch learn whether the
  // camera clock reads the host's CLOCK_REALTIME (PTP to the host's clock, or
  // a software camera). The latest trigger-to-exposure seen, doubled (a few
  // samples underestimate the worst), becomes the camera's trigger jitter,
  // which the planner spaces shots by: a real camera answers a software
  // trigger in microseconds, so this costs it nothing.
  Status checkSoftwareTrigger() {
    trigger_check = nlohmann::json();
    system_shift_ns = 0;
    model.trigger_jitter_ns = 0;
    if (params.trigger != TriggerMode::Software || params.trigger_check_frames == 0) return {};
    ArvCamera* cam = camera.get();
    GErr err;
    GRef<ArvStream> s(arv_camera_create_stream(cam, nullptr, nullptr, err.out()));
    if (!s || err.failed()) return err.toError(id, "cannot create the stream for the trigger check");
    if (is_gv) setStreamOptions(s.get());
    const std::size_t bytes = arv_camera_get_payload(cam, err.out());
    if (err.failed()) return err.toError(id, "cannot read PayloadSize");
    for (int i = 0; i < 4; ++i) arv_stream_push_buffer(s.get(), arv_buffer_new_allocate(bytes));
    arv_camera_start_acquisition(cam, err.out());
    if (err.failed()) return err.toError(id, "cannot start acquisition for the trigger check");
    struct Sample {
      TimeNs trigger_mono, trigger_real, camera_ns;
    };
    std::vector<Sample> samples;
    std::vector<TimeNs> latency;
    bool realtime_clock = true;
    Status failure;
    for (int i = 0; i < params.trigger_check_frames && failure; ++i) {
      const TimeNs offset = realtimeOffset();
      const TimeNs t = monoNow();
      arv_camera_software_trigger(cam, err.out());
      if (err.failed()) {
        failure = err.toError(id, "software trigger failed during the trigger check");
        break;
      }
      // Waited for as a take waits (the fake-camera wait bug: wake reads),
      // then up to 1 s, far beyond any trigger poll.
      ArvBuffer* b = nullptr;
      const TimeNs due = t + model.trigger_to_exposure_ns + model.exposure_ns + model.readout_ns;
      for (int w = 1; !b && params.wake_after_ns > 0 && w <= kMaxWakeReads; ++w) {
        const TimeNs left = due + w * params.wake_after_ns - monoNow();
        b = arv_stream_timeout_pop_buffer(s.get(), static_cast<guint64>(std::max<TimeNs>(left, 0) / kMicrosecond));
        guint32 v = 0;
        if (!b && is_gv) arv_device_read_register(device, kBootstrapHeartbeatTimeout, &v, nullptr);
      }
      if (!b) b = arv_stream_timeout_pop_buffer(s.get(), 1000000);
      if (!b) continue;
      const TimeNs received = monoNow();
      if (arv_buffer_get_status(b) == ARV_BUFFER_STATUS_SUCCESS) {
        const auto cam_ns = static_cast<TimeNs>(arv_buffer_get_timestamp(b));
        const TimeNs real_delay = cam_ns - (t + offset);
        if (real_delay < -kMillisecond || real_delay > kSecond) realtime_clock = false;
        samples.push_back({t, t + offset, cam_ns});
        latency.push_back(exposureStart(b, received) - t);
      }
      arv_stream_push_buffer(s.get(), b);
    }
    arv_camera_stop_acquisition(cam, nullptr);
    if (!failure) return failure;
    counters.add("trigger_check_frames", samples.size());
    if (samples.empty())
      return deviceError(id, "no_exposure",
                         id + ": the camera sent no frame for any of " + std::to_string(params.trigger_check_frames) +
                             " software triggers (1 s each): it does not expose on TriggerSoftware");
    if (params.timestamp == TimestampSource::Auto && ts_live == TimestampSource::System && realtime_clock) {
      ts_live = TimestampSource::HostRealtime;
      latency.clear();
      for (const Sample& x : samples)
        latency.push_back(x.camera_ns - x.trigger_real);
    }
    auto [lo, hi] = std::minmax_element(latency.begin(), latency.end());
    TimeNs lmin = *lo, lmax = *hi;
    if (ts_live == TimestampSource::System && lmin < kMillisecond) {
      // Receive time less exposure and readout came out before the trigger:
      // readout_ms overstates the transfer. Shift so the fastest frame
      // starts 1 ms after its trigger (the window is what it must land in).
      system_shift_ns = kMillisecond - lmin;
      lmax += system_shift_ns;
      lmin = kMillisecond;
    }
    model.trigger_jitter_ns = 2 * std::max<TimeNs>(0, lmax - model.trigger_to_exposure_ns);
    trigger_check = {{"frames", samples.size()},
                     {"triggers", params.trigger_check_frames},
                     {"latency_ms", {{"min", nsToMs(lmin)}, {"max", nsToMs(lmax)}}},
                     {"jitter_ms", nsToMs(model.trigger_jitter_ns)}};
    if (system_shift_ns > 0) trigger_check["system_shift_ms"] = nsToMs(system_shift_ns);
    if (model.trigger_jitter_ns > 5 * kMillisecond)
      spdlog::warn("aravis camera {}: software trigger to exposure took up to {:.1f} ms ({} of {} triggers): "
                   "shots are spaced {:.1f} ms further apart for it",
                   id, nsToMs(lmax), samples.size(), params.trigger_check_frames, nsToMs(model.trigger_jitter_ns));
    return {};
  }

  // Aravis applies "socket-buffer-size" only when its stream thread starts
  // the first frame, so until then the GVSP socket has the kernel default
  // (net.core.rmem_default, 212992 B: 12 datagrams of 9000 B on loopback, not
  // two frames of 38 KB). A camera that buffered frames while acquisition
  // started sends them back to back, and a stream thread a few ms late loses
  // them there (the fake camera cannot resend). So the size is set here,
  // before acquisition; Aravis later sets the same value again.
  void applySocketBufferNow() {
    socket_buffer_kernel_bytes = 0;
    auto* gv_stream = ARV_GV_STREAM(stream.get());
    auto* host_address =
        G_INET_SOCKET_ADDRESS(arv_gv_device_get_interface_address(ARV_GV_DEVICE(device)));
    sockaddr_in bound{};
    if (!host_address ||
        !g_socket_address_to_native(G_SOCKET_ADDRESS(host_address), &bound, sizeof bound, nullptr) ||
        bound.sin_family != AF_INET) {
      spdlog::warn("aravis camera {}: no IPv4 stream address; socket buffer applies from the first frame",
                   id);
      return;
    }
    bound.sin_port = htons(arv_gv_stream_get_port(gv_stream));
    const int fd = udpSocketBoundTo(bound);
    int bytes = params.socket_buffer_bytes;
    if (fd < 0 || setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &bytes, sizeof bytes) != 0) {
      spdlog::warn("aravis camera {}: stream socket not found; socket buffer applies from the first frame", id);
      return;
    }
    socklen_t len = sizeof bytes;
    if (getsockopt(fd, SOL_SOCKET, SO_RCVBUF, &bytes, &len) != 0) bytes = 0;
    socket_buffer_kernel_bytes = bytes;
    // The kernel doubles what it grants (bookkeeping overhead) and caps the
    // request at net.core.rmem_max.
    if (bytes / 2 < params.socket_buffer_bytes)
      spdlog::warn("aravis camera {}: socket buffer {} B asked, {} B granted: raise net.core.rmem_max", id,
                   params.socket_buffer_bytes, bytes / 2);
  }

  void buildInfo(const std::string& name) {
    ArvCamera* cam = camera.get();
    // Copied at once: the string a getter returns may live in a buffer that
    // the next feature read reallocates (ASan caught a read after that free).
    auto str = [](const char* s) { return std::string(s ? s : ""); };
    const std::string vendor = str(arv_camera_get_vendor_name(cam, nullptr));
    const std::string model_name = str(arv_camera_get_model_name(cam, nullptr));
    const std::string serial = str(arv_camera_get_device_serial_number(cam, nullptr));
    const std::string device_id = str(arv_camera_get_device_id(cam, nullptr));
    std::string timestamp = toString(ts_live);
    info = {{"model", vendor + " " + model_name},
            {"serial", serial},
            {"device_id", device_id},
            {"address", name},
            {"protocol", is_gv ? "GigE Vision" : "USB3 Vision"},
            {"pixel_format", params.pixel_format},
            {"bit_depth", params.bit_depth},
            {"width", model.calibration.width},
            {"height", model.calibration.height},
            {"offset_x", params.offset_x},
            {"offset_y", params.offset_y},
            {"exposure_ms", params.exposure_us / 1000.0},
            {"trigger", {{"mode", toString(params.trigger)}, {"selector", "FrameStart"}, {"source", triggerSource()}}},
            {"timestamp", {{"source", timestamp}}},
            {"payload_bytes", payload},
            {"stream_buffers", params.stream_buffers},
            {"watchdog_ms", params.watchdog_ms}};
    if (params.has_gain) info["gain"] = params.gain;
    if (params.has_black_level) info["black_level"] = params.black_level;
    if (ts_live == TimestampSource::Latch) info["timestamp"]["latch_rtt_us"] = nsToMs(latch_rtt_ns) * 1000.0;
    if (params.timestamp == TimestampSource::Auto && ts_live == TimestampSource::System)
      info["timestamp"]["why"] = "camera has no timestamp latch: host receive time minus exposure and readout";
    if (params.timestamp == TimestampSource::Auto && ts_live == TimestampSource::HostRealtime)
      info["timestamp"]["why"] = "no timestamp latch, and the trigger check found the camera clock reading the "
                                 "host's CLOCK_REALTIME";
    if (!trigger_check.is_null()) info["trigger"]["check"] = trigger_check;
    if (is_gv) {
      info["packet_size"] = params.packet_size;
      info["socket_buffer"] = {{"mode", "fixed"},
                               {"bytes", params.socket_buffer_bytes},
                               {"kernel_bytes", socket_buffer_kernel_bytes}};
      info["packet_resend"] = params.packet_resend;
      info["packet_socket"] = false;
      info["heartbeat_timeout_ms"] = params.heartbeat_timeout_ms;
    }
  }

  // --- watchdog ------------------------------------------------------------
  // A vanished camera shows as an unanswered GVCP read of our own (bound:
  // watchdog_ms + probe_retries x probe_timeout_ms), or as control-lost from
  // Aravis's heartbeat thread, or as a failed call, whichever comes first.
  void startWatchdog() {
    std::lock_guard<std::mutex> g(wd_mutex);
    wd_stop = false;
    wd_thread = std::thread([this] { watchdog(); });
  }
  void stopWatchdog() {
    {
      std::lock_guard<std::mutex> g(wd_mutex);
      wd_stop = true;
    }
    wd_cv.notify_all();
    if (wd_thread.joinable()) wd_thread.join();
  }
  void watchdog() {
    std::unique_lock<std::mutex> lk(wd_mutex);
    while (!wd_stop) {
      wd_cv.wait_for(lk, std::chrono::milliseconds(params.watchdog_ms), [&] { return wd_stop; });
      if (wd_stop) break;
      if (lost) continue;
      lk.unlock();
      const bool ok = probe();
      lk.lock();
      if (!ok && !lost.exchange(true)) {
        counters.add("watchdog_failures");
        spdlog::warn("aravis camera {}: register read failed: link lost", id);
      }
    }
  }
  bool probe() {
    counters.add("watchdog_reads");
    if (probe_link.hasTarget()) return probe_link.alive(params.probe_timeout_ms, params.probe_retries);
    std::shared_lock<std::shared_mutex> h(handle_mutex);  // USB3 Vision: a feature read through Aravis
    if (!camera) return false;
    GErr err;
    (void)arv_camera_get_integer(camera.get(), "Width", err.out());
    return !err.failed();
  }

  // True when the camera answers a link check now (bounded:
  // probe_retries x probe_timeout_ms).
  bool checkLinkNow() {
    std::lock_guard<std::mutex> g(check_mutex);
    if (probe_link.hasTarget()) {
      if (check_link.target() != probe_link.target()) check_link.setTarget(probe_link.target());
      return check_link.alive(params.probe_timeout_ms, params.probe_retries);
    }
    return probe();
  }

  // --- software trigger thread ---------------------------------------------
  void startTriggerThread() {
    std::lock_guard<std::mutex> g(trig_mutex);
    if (trig_thread.joinable()) return;
    trig_stop = false;
    trig_thread = std::thread([this] { triggerWriter(); });
  }
  void stopTriggerThread() {
    {
      std::lock_guard<std::mutex> g(trig_mutex);
      trig_stop = true;
    }
    trig_cv.notify_all();
    if (trig_thread.joinable()) trig_thread.join();  // bounded by one Aravis write
  }
  void triggerWriter() {
    std::unique_lock<std::mutex> lk(trig_mutex);
    for (;;) {
      trig_cv.wait(lk, [&] { return trig_stop || trig_requested > trig_done; });
      if (trig_stop) break;
      const std::uint64_t gen = trig_requested;
      lk.unlock();
      Result<TimeNs> r = writeSoftwareTrigger();
      lk.lock();
      trig_done = gen;
      trig_result = std::move(r);
      trig_cv.notify_all();
    }
  }
  Result<TimeNs> writeSoftwareTrigger() {
    std::shared_lock<std::shared_mutex> h(handle_mutex);
    if (!camera) return deviceError(id, "not_open", id + ": camera is not open");
    GErr err;
    const TimeNs t = monoNow();
    arv_camera_software_trigger(camera.get(), err.out());
    if (err.failed()) {
      if (err.linkLost() && !lost.exchange(true))
        spdlog::warn("aravis camera {}: software trigger failed: link lost", id);
      return err.toError(id, "software trigger failed");
    }
    counters.add("software_triggers");
    if (params.wake_after_ns > 0) {
      wakes_left = kMaxWakeReads;
      next_wake_ns = t + model.trigger_to_exposure_ns + model.exposure_ns + model.readout_ns + params.wake_after_ns;
    }
    return t;
  }

  // --- acquisition -----------------------------------------------------------
  Status startAcquisition() {
    // Caller holds acq_mutex and the shared (or unique) handle lock.
    GErr err;
    arv_camera_start_acquisition(camera.get(), err.out());
    if (err.failed()) return err.toError(id, "cannot start acquisition");
    acq_stop = false;
    acq_thread = std::thread([this] { acquire(); });
    return {};
  }
  void stopAcquisition(bool tell_camera) {
    acq_stop = true;
    if (acq_thread.joinable()) acq_thread.join();
    if (tell_camera && camera && !lost) {
      GErr err;
      arv_camera_stop_acquisition(camera.get(), err.out());
      if (err.failed()) spdlog::warn("aravis camera {}: stop acquisition: {}", id, err.message());
    }
  }

  void acquire() {
    while (!acq_stop) {
      std::shared_lock<std::shared_mutex> h(handle_mutex);
      if (!stream) break;
      TimeNs wait = kPopSlice;
      const TimeNs wake = next_wake_ns.load();
      if (wake > 0) wait = std::clamp(wake - monoNow(), 500 * kMicrosecond, kPopSlice);
      ArvBuffer* buf = arv_stream_timeout_pop_buffer(stream.get(), static_cast<guint64>(wait / kMicrosecond));
      if (!buf) {
        maybeWake();
        continue;
      }
      const TimeNs received = monoNow();
      next_wake_ns = 0;
      handleBuffer(buf, received);
      arv_stream_push_buffer(stream.get(), buf);
    }
  }

  // The fake camera's wait loop can sleep ~100 ms with a software trigger
  // pending; any GVCP packet wakes it. Only armed by softwareTrigger().
  void maybeWake() {
    const TimeNs wake = next_wake_ns.load();
    if (wake == 0 || monoNow() < wake) return;
    if (wakes_left.fetch_sub(1) <= 0) {
      next_wake_ns = 0;
      return;
    }
    GErr err;
    guint32 v = 0;
    if (is_gv) arv_device_read_register(device, kBootstrapHeartbeatTimeout, &v, err.out());
    counters.add("wake_reads");
    next_wake_ns = monoNow() + params.wake_after_ns;
  }

  void handleBuffer(ArvBuffer* buf, TimeNs received) {
    const std::uint64_t seq = sequence++;
    counters.add("buffers_received");
    const ArvBufferStatus status = arv_buffer_get_status(buf);
    if (arv_buffer_get_payload_type(buf) != ARV_BUFFER_PAYLOAD_TYPE_IMAGE && status == ARV_BUFFER_STATUS_SUCCESS) {
      counters.add("frames_dropped_not_image");
      return;
    }
    const bool complete = status == ARV_BUFFER_STATUS_SUCCESS;
    if (!complete) counters.add("frames_incomplete_" + bufferStatusName(status));
    const int w = model.calibration.width, h = model.calibration.height;
    const std::size_t pixels = static_cast<std::size_t>(w) * static_cast<std::size_t>(h);
    size_t size = 0;
    const auto* data = static_cast<const std::uint8_t*>(arv_buffer_get_data(buf, &size));
    // An incomplete buffer reports what arrived; it still holds `payload`
    // bytes (we allocated them), the missing packets' parts left stale.
    if (!complete) size = payload;
    const bool eight_bit = params.pixel_format == "Mono8";
    const std::size_t need = pixels * (eight_bit ? 1 : 2);
    if (complete && (arv_buffer_get_image_width(buf) != w || arv_buffer_get_image_height(buf) != h ||
                     arv_buffer_get_image_pixel_format(buf) != pixelFormatCode(params.pixel_format))) {
      counters.add("frames_dropped_format");
      return;
    }
    if (!data || size < need) {
      counters.add("frames_dropped_short");
      return;
    }
    FrameSink out;
    std::shared_ptr<BufferPool> p;
    {
      std::lock_guard<std::mutex> g(sink_mutex);
      out = sink;
      p = pool;
    }
    if (!p) {  // stop() raced with this frame
      counters.add("frames_dropped_stopped");
      return;
    }
    PooledBuffer px = p->tryAcquire();
    if (!px) {
      counters.add("frames_dropped_no_buffer");
      return;
    }
    auto* dst = reinterpret_cast<std::uint16_t*>(px.data());
    if (eight_bit) {
      for (std::size_t i = 0; i < pixels; ++i) dst[i] = data[i];
    } else {
      // GVSP/U3V pixel data are little-endian (PFNC).
      for (std::size_t i = 0; i < pixels; ++i)
        dst[i] = static_cast<std::uint16_t>(data[2 * i] | (data[2 * i + 1] << 8));
    }
    Frame f;
    f.camera = id;
    f.sequence = seq;
    f.timestamp_ns = exposureStart(buf, received);
    f.delivered_ns = monoNow();
    f.width = w;
    f.height = h;
    f.bit_depth = params.bit_depth;
    f.status = complete ? FrameStatus::Ok : FrameStatus::Corrupt;
    f.pixels = std::move(px);
    counters.add(complete ? "frames_received" : "frames_received_corrupt");
    if (out) out(std::move(f));
  }

  TimeNs exposureStart(ArvBuffer* buf, TimeNs received) const {
    const auto cam_ns = static_cast<TimeNs>(arv_buffer_get_timestamp(buf));
    switch (ts_live) {
      case TimestampSource::Latch: return cam_ns + latch_offset_ns;
      case TimestampSource::HostRealtime: return cam_ns - realtimeOffset();
      default: break;
    }
    // System: the host's receive time (Aravis stamps CLOCK_REALTIME when the
    // frame completes), less the time the camera needed to get it there.
    TimeNs sys = static_cast<TimeNs>(arv_buffer_get_system_timestamp(buf));
    sys = sys > 0 ? sys - realtimeOffset() : received;
    return sys - model.exposure_ns - model.readout_ns + system_shift_ns;
  }

  std::map<std::string, std::uint64_t> streamStats() const {
    std::map<std::string, std::uint64_t> out = stream_stats_closed;
    if (!stream) return out;
    ArvStream* s = stream.get();
    const guint n = arv_stream_get_n_infos(s);
    for (guint i = 0; i < n; ++i) {
      if (arv_stream_get_info_type(s, i) != G_TYPE_UINT64) continue;
      const char* name = arv_stream_get_info_name(s, i);
      if (name) out[std::string("stream_") + name] += arv_stream_get_info_uint64(s, i);
    }
    return out;
  }
};

AravisCamera::AravisCamera(std::string id, AravisCameraParams params, CameraCalibration calibration)
    : impl_(std::make_unique<Impl>(*this, std::move(id), std::move(params), calibration)) {}

AravisCamera::~AravisCamera() { close(); }

const std::string& AravisCamera::id() const { return impl_->id; }

Status AravisCamera::open() {
  Impl& m = *impl_;
  {
    std::unique_lock<std::shared_mutex> h(m.handle_mutex);
    if (m.camera) return {};
    if (Status st = m.connect(); !st) {
      m.disconnect();
      return st;
    }
  }
  m.startWatchdog();
  if (m.params.trigger == TriggerMode::Software) m.startTriggerThread();
  std::lock_guard<std::mutex> g(registryMutex());
  registry()[m.id] = this;
  return {};
}

void AravisCamera::close() {
  Impl& m = *impl_;
  {
    std::lock_guard<std::mutex> g(registryMutex());
    auto it = registry().find(m.id);
    if (it != registry().end() && it->second == this) registry().erase(it);
  }
  stop();
  m.stopWatchdog();
  m.stopTriggerThread();
  std::unique_lock<std::shared_mutex> h(m.handle_mutex);
  m.stream_stats_closed = m.streamStats();
  m.disconnect();
}

Status AravisCamera::recover() {
  Impl& m = *impl_;
  m.stopWatchdog();
  // Still gone: say so at once, leaving the old handles alone (tearing down
  // a GigE device whose peer is gone costs Aravis seconds of GVCP retries).
  // Only for a camera configured by address: one found by serial or id may
  // come back at another address, which only a new resolve finds.
  const bool by_address = !m.params.device.empty() && m.probe_link.target() == m.params.device;
  if (by_address && m.probe_link.hasTarget() &&
      !m.probe_link.alive(m.params.probe_timeout_ms, m.params.probe_retries)) {
    m.startWatchdog();
    m.lost = true;
    return deviceError(m.id, "disconnected",
                       m.id + ": still no answer from " + m.probe_link.target() + "; not reconnecting yet");
  }
  bool was_acquiring = false;
  {
    std::lock_guard<std::mutex> g(m.acq_mutex);
    was_acquiring = m.acquiring;
    m.stopAcquisition(false);
  }
  Status st;
  {
    std::unique_lock<std::shared_mutex> h(m.handle_mutex);
    m.stream_stats_closed = m.streamStats();
    m.disconnect();
    st = m.connect();
    if (!st) m.disconnect();
    else m.counters.add("reconnects");
  }
  m.startWatchdog();
  if (!st) {
    m.lost = true;
    return st;
  }
  if (was_acquiring) {
    std::shared_lock<std::shared_mutex> h(m.handle_mutex);
    std::lock_guard<std::mutex> g(m.acq_mutex);
    if (Status s2 = m.startAcquisition(); !s2) {
      m.acquiring = false;
      return s2;
    }
  }
  return {};
}

nlohmann::json AravisCamera::info() const {
  std::shared_lock<std::shared_mutex> h(impl_->handle_mutex);
  nlohmann::json j = impl_->info;
  if (j.empty()) j = {{"device", impl_->params.device}, {"serial", impl_->params.serial}, {"connected", false}};
  return j;
}

nlohmann::json AravisCamera::counters() const {
  nlohmann::json j = impl_->counters.toJson();
  std::shared_lock<std::shared_mutex> h(impl_->handle_mutex);
  for (const auto& [k, v] : impl_->streamStats()) j[k] = v;
  return j;
}

bool AravisCamera::disconnected() const { return impl_->lost.load(); }

CameraModel AravisCamera::model() const { return impl_->model; }

Status AravisCamera::start(FrameSink sink, std::shared_ptr<BufferPool> pool) {
  Impl& m = *impl_;
  if (!pool || pool->bufferBytes() < m.model.frameBytes())
    return deviceError(m.id, "bad_pool", m.id + ": frame buffers are smaller than a frame");
  if (m.lost) return deviceError(m.id, "disconnected", m.id + ": camera link is lost");
  std::shared_lock<std::shared_mutex> h(m.handle_mutex);
  if (!m.camera) return deviceError(m.id, "not_open", m.id + ": camera is not open");
  std::lock_guard<std::mutex> g(m.acq_mutex);
  if (m.acquiring) return makeError(ErrorCode::NotAllowed, "already_started", m.id + ": acquisition already running");
  {
    std::lock_guard<std::mutex> s(m.sink_mutex);
    m.sink = std::move(sink);
    m.pool = std::move(pool);
  }
  if (Status st = m.startAcquisition(); !st) {
    std::lock_guard<std::mutex> s(m.sink_mutex);
    m.sink = nullptr;
    m.pool.reset();
    return st;
  }
  m.acquiring = true;
  return {};
}

void AravisCamera::stop() {
  Impl& m = *impl_;
  std::lock_guard<std::mutex> g(m.acq_mutex);
  if (!m.acquiring) return;
  {
    std::shared_lock<std::shared_mutex> h(m.handle_mutex);
    m.stopAcquisition(true);
  }
  m.acquiring = false;
  std::lock_guard<std::mutex> s(m.sink_mutex);
  m.sink = nullptr;
  m.pool.reset();
}

Status AravisCamera::beginSoftwareTrigger() {
  Impl& m = *impl_;
  if (m.lost) return deviceError(m.id, "disconnected", m.id + ": camera link is lost");
  if (m.params.trigger != TriggerMode::Software)
    return deviceError(m.id, "wrong_trigger_mode",
                       m.id + ": software trigger on a camera configured for trigger \"" + toString(m.params.trigger) +
                           "\"");
  std::lock_guard<std::mutex> g(m.trig_mutex);
  if (!m.trig_thread.joinable()) return deviceError(m.id, "not_open", m.id + ": camera is not open");
  if (m.trig_requested != m.trig_done)
    return deviceError(m.id, "busy", m.id + ": the previous software trigger is still unanswered");
  ++m.trig_requested;
  m.trig_begun_ns = monoNow();
  m.trig_cv.notify_all();
  return {};
}

Result<TimeNs> AravisCamera::awaitSoftwareTrigger() {
  Impl& m = *impl_;
  std::unique_lock<std::mutex> lk(m.trig_mutex);
  const auto done = [&] { return m.trig_done == m.trig_requested; };
  const auto check_after = std::chrono::milliseconds(m.params.probe_timeout_ms);
  if (!m.trig_cv.wait_for(lk, check_after, done)) {
    // Slow to answer: is anybody there? (The write itself cannot be cut
    // short; the trigger thread finishes it, and recover() waits for it.)
    lk.unlock();
    const bool alive = m.checkLinkNow();
    lk.lock();
    if (!done()) {
      if (!alive) {
        m.counters.add("trigger_link_checks_failed");
        if (!m.lost.exchange(true))
          spdlog::warn("aravis camera {}: software trigger unanswered and no answer to a link check: link lost", m.id);
        return deviceError(m.id, "disconnected",
                           m.id + ": no answer to the software trigger within " +
                               std::to_string(m.params.probe_timeout_ms) + " ms nor to " +
                               std::to_string(m.params.probe_retries) + " link checks: the camera is gone");
      }
      m.counters.add("trigger_writes_slow");
      // Alive: Aravis's own retries end the write (about 2.5 s at most).
      if (!m.trig_cv.wait_for(lk, std::chrono::seconds(5), done))
        return deviceError(m.id, "timeout", m.id + ": software trigger write did not finish in 5 s");
    }
  }
  return m.trig_result;
}

Result<TimeNs> AravisCamera::softwareTrigger() {
  if (Status st = beginSoftwareTrigger(); !st) return std::move(st).error();
  return awaitSoftwareTrigger();
}

bool AravisCamera::probeLink() {
  Impl& m = *impl_;
  if (m.lost) return false;
  if (m.checkLinkNow()) return true;
  m.counters.add("link_checks_failed");
  if (!m.lost.exchange(true)) spdlog::warn("aravis camera {}: no answer to a link check: link lost", m.id);
  return false;
}

Status withOpenCamera(const std::string& id, const std::function<Status(AravisCamera&)>& fn) {
  std::lock_guard<std::mutex> g(registryMutex());
  auto it = registry().find(id);
  if (it == registry().end())
    return deviceError(id, "disconnected", id + " is not an open aravis camera");
  return fn(*it->second);
}

}  // namespace polarig::drivers::aravis
