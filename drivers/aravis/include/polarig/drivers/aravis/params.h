// The "aravis" camera back end's params (devices[i].params), parsed and
// checked before any camera is touched, so a bad rig config fails at load
// time with the field named. docs/backends/aravis.md lists every field.
// Thread-safety: reentrant (plain values).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "polarig/common/clock.h"
#include "polarig/common/result.h"
#include "polarig/drivers/registry.h"

namespace polarig::drivers::aravis {

enum class TriggerMode { Software, Line, Action };
enum class TimestampSource { Auto, Latch, HostRealtime, System };

std::string toString(TriggerMode m);
std::string toString(TimestampSource s);

struct ActionKeys {
  std::uint32_t device_key = 0;
  std::uint32_t group_key = 0;
  std::uint32_t group_mask = 0;
};

struct AravisCameraParams {
  std::string where;  // "rig.json: devices[2]", for errors found at open
  // Which camera: an Aravis device id ("Aravis-Fake-GV01", "Basler-2134...")
  // or an IPv4 address ("127.0.0.2", no discovery); or else a serial number,
  // found by discovery.
  std::string device;
  std::string serial;

  std::string pixel_format = "Mono16";  // Mono8 | Mono12 | Mono16
  int bit_depth = 16;                   // significant bits in the frames
  int offset_x = 0, offset_y = 0;       // region; width/height = calibration
  double exposure_us = 5000;
  bool has_gain = false;
  double gain = 0;
  bool has_black_level = false;
  double black_level = 0;

  TriggerMode trigger = TriggerMode::Line;
  std::string trigger_line = "Line0";   // TriggerSource for "line"
  std::string trigger_activation;       // e.g. "RisingEdge"; empty: left as is
  std::string action_source = "Action1";  // TriggerSource for "action"
  ActionKeys action;

  // GigE Vision transport (ignored for USB3 Vision cameras).
  int packet_size = 9000;                     // GevSCPSPacketSize, adjustment off
  int socket_buffer_bytes = 4 * 1024 * 1024;  // SO_RCVBUF, FIXED
  bool packet_resend = true;
  int packet_timeout_ms = 20;
  int frame_retention_ms = 200;
  int heartbeat_timeout_ms = 3000;  // camera side: drops control after this
  int watchdog_ms = 200;            // host side: link check period
  int probe_timeout_ms = 50;        // our own GVCP read: answer within this
  int probe_retries = 3;            // ...this many times before "gone"
  int stream_buffers = 8;           // Aravis buffers queued on the stream

  TimestampSource timestamp = TimestampSource::Auto;
  int latch_tries = 5;

  // Camera timing for the planner and for "system" timestamps.
  TimeNs trigger_to_exposure_ns = 20 * kMicrosecond;
  TimeNs readout_ns = 10 * kMillisecond;
  // The fake-camera wait bug: if no frame this long after a frame was due
  // (software trigger only), read a register and wait again. 0: off.
  TimeNs wake_after_ns = 5 * kMillisecond;
  // Software trigger only: at open and recover, this many triggers, each
  // waited for, measure the camera (docs/backends/aravis.md "Trigger check").
  // 0: off (the trigger jitter is then 0 and `auto` cannot find a REALTIME clock).
  int trigger_check_frames = 8;
};

// Errors are InvalidParams naming `c.where + ".params.<field>"`.
Result<AravisCameraParams> parseCameraParams(const DeviceConfig& c);

// "aravis-software": {"cameras": [ids]}. "aravis-action": {"device_key",
// "group_key", "group_mask", "destinations": ["127.0.0.2", ...] or a
// broadcast address, "port": 3956, "ack": bool, "ack_timeout_ms": 20}.
struct SoftwareTriggerParams {
  std::vector<std::string> cameras;
};
struct ActionTriggerParams {
  ActionKeys keys;
  std::vector<std::string> destinations{"255.255.255.255"};
  int port = 3956;
  bool ack = false;
  int ack_timeout_ms = 20;
};
Result<SoftwareTriggerParams> parseSoftwareTriggerParams(const DeviceConfig& c);
Result<ActionTriggerParams> parseActionTriggerParams(const DeviceConfig& c);

}  // namespace polarig::drivers::aravis
