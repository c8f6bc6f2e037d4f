#include "polarig/drivers/aravis/params.h"

#include <cmath>
#include <set>

namespace polarig::drivers::aravis {

std::string toString(TriggerMode m) {
  switch (m) {
    case TriggerMode::Software: return "software";
    case TriggerMode::Line: return "line";
    case TriggerMode::Action: return "action";
  }
  return "line";
}

std::string toString(TimestampSource s) {
  switch (s) {
    case TimestampSource::Auto: return "auto";
    case TimestampSource::Latch: return "latch";
    case TimestampSource::HostRealtime: return "host_realtime";
    case TimestampSource::System: return "system";
  }
  return "auto";
}

namespace {

// Reads params fields with errors that name the field. The first error wins.
class Reader {
 public:
  Reader(const DeviceConfig& c, std::set<std::string> known) : c_(c), known_(std::move(known)) {}

  Status checkShape() {
    if (!c_.params.is_object())
      return paramError(c_.where + ".params", "bad_type", c_.where + ": params must be an object");
    for (const auto& [k, v] : c_.params.items())
      if (!known_.count(k))
        return paramError(field(k), "unknown_field",
                          c_.where + ": params." + k + " is not a parameter of backend \"" + c_.backend + "\"");
    return {};
  }

  std::string field(const std::string& key) const { return c_.where + ".params." + key; }
  bool has(const char* key) const { return c_.params.contains(key); }

  Status text(const char* key, std::string& out, const std::vector<std::string>& allowed = {}) {
    if (!has(key)) return {};
    const auto& v = c_.params.at(key);
    if (!v.is_string() || v.get<std::string>().empty())
      return paramError(field(key), "bad_type", c_.where + ": params." + key + " must be a non-empty string");
    const std::string s = v.get<std::string>();
    if (!allowed.empty()) {
      bool found = false;
      std::string list;
      for (const auto& a : allowed) {
        found = found || a == s;
        list += (list.empty() ? "\"" : ", \"") + a + "\"";
      }
      if (!found)
        return paramError(field(key), "bad_value",
                          c_.where + ": params." + key + " is \"" + s + "\"; expected one of " + list);
    }
    out = s;
    return {};
  }

  Status number(const char* key, double lo, double hi, double& out) {
    if (!has(key)) return {};
    const auto& v = c_.params.at(key);
    if (!v.is_number())
      return paramError(field(key), "bad_type", c_.where + ": params." + key + " must be a number");
    const double d = v.get<double>();
    if (!(d >= lo && d <= hi))
      return paramError(field(key), "out_of_range",
                        c_.where + ": params." + key + " = " + v.dump() + " is outside [" + fmt(lo) +
                            ", " + fmt(hi) + "]");
    out = d;
    return {};
  }

  Status integer(const char* key, double lo, double hi, int& out) {
    double d = out;
    if (Status st = number(key, lo, hi, d); !st) return st;
    if (std::floor(d) != d)
      return paramError(field(key), "bad_type", c_.where + ": params." + key + " must be an integer");
    out = static_cast<int>(d);
    return {};
  }

  Status u32(const char* key, std::uint32_t& out, bool required) {
    if (!has(key)) {
      if (required)
        return paramError(field(key), "missing", c_.where + ": params." + key + " is required");
      return {};
    }
    double d = 0;
    if (Status st = number(key, 0, 4294967295.0, d); !st) return st;
    if (std::floor(d) != d)
      return paramError(field(key), "bad_type", c_.where + ": params." + key + " must be an integer");
    out = static_cast<std::uint32_t>(d);
    return {};
  }

  Status boolean(const char* key, bool& out) {
    if (!has(key)) return {};
    const auto& v = c_.params.at(key);
    if (!v.is_boolean())
      return paramError(field(key), "bad_type", c_.where + ": params." + key + " must be true or false");
    out = v.get<bool>();
    return {};
  }

  Status millis(const char* key, double lo, double hi, TimeNs& out) {
    double ms = nsToMs(out);
    if (Status st = number(key, lo, hi, ms); !st) return st;
    out = msToNs(ms);
    return {};
  }

 private:
  static std::string fmt(double d) {
    nlohmann::json j = d;
    if (std::floor(d) == d && std::fabs(d) < 1e15) j = static_cast<long long>(d);
    return j.dump();
  }
  const DeviceConfig& c_;
  std::set<std::string> known_;
};

}  // namespace

Result<AravisCameraParams> parseCameraParams(const DeviceConfig& c) {
  Reader r(c, {"device", "serial", "pixel_format", "bit_depth", "offset_x", "offset_y", "width", "height",
               "exposure_ms", "gain", "black_level", "trigger", "trigger_line", "trigger_activation",
               "action_source", "device_key", "group_key", "group_mask", "packet_size",
               "socket_buffer_bytes", "packet_resend", "packet_timeout_ms", "frame_retention_ms",
               "heartbeat_timeout_ms", "watchdog_ms", "probe_timeout_ms", "probe_retries", "stream_buffers", "timestamp", "latch_tries",
               "trigger_to_exposure_ms", "readout_ms", "wake_after_ms", "trigger_check_frames"});
  if (Status st = r.checkShape(); !st) return std::move(st).error();
  AravisCameraParams p;
  p.where = c.where;
  const auto& cal = c.calibration;
  if (cal.width <= 0 || cal.height <= 0)
    return paramError(c.where + ".calibration", "bad_calibration",
                      c.where + ": an aravis camera needs calibration width and height (the region)");

  std::string trigger, timestamp;
  double exposure_ms = p.exposure_us / 1000.0;
  int width = cal.width, height = cal.height;
  for (Status st :
       {r.text("device", p.device), r.text("serial", p.serial),
        r.text("pixel_format", p.pixel_format, {"Mono8", "Mono12", "Mono16"}),
        r.integer("offset_x", 0, 65535, p.offset_x), r.integer("offset_y", 0, 65535, p.offset_y),
        r.integer("width", 1, 65535, width), r.integer("height", 1, 65535, height),
        r.number("exposure_ms", 0.001, 10000, exposure_ms),
        r.text("trigger", trigger, {"software", "line", "action"}), r.text("trigger_line", p.trigger_line),
        r.text("trigger_activation", p.trigger_activation), r.text("action_source", p.action_source),
        r.integer("packet_size", 576, 65500, p.packet_size),
        r.integer("socket_buffer_bytes", 65536, 1 << 30, p.socket_buffer_bytes),
        r.boolean("packet_resend", p.packet_resend), r.integer("packet_timeout_ms", 1, 1000, p.packet_timeout_ms),
        r.integer("frame_retention_ms", 1, 10000, p.frame_retention_ms),
        r.integer("heartbeat_timeout_ms", 500, 60000, p.heartbeat_timeout_ms),
        r.integer("watchdog_ms", 10, 10000, p.watchdog_ms),
        r.integer("probe_timeout_ms", 1, 2000, p.probe_timeout_ms), r.integer("probe_retries", 1, 20, p.probe_retries), r.integer("stream_buffers", 2, 256, p.stream_buffers),
        r.text("timestamp", timestamp, {"auto", "latch", "host_realtime", "system"}),
        r.integer("latch_tries", 1, 100, p.latch_tries),
        r.millis("trigger_to_exposure_ms", 0, 1000, p.trigger_to_exposure_ns),
        r.millis("readout_ms", 0, 10000, p.readout_ns), r.millis("wake_after_ms", 0, 1000, p.wake_after_ns),
        r.integer("trigger_check_frames", 0, 100, p.trigger_check_frames)})
    if (!st) return std::move(st).error();

  if (p.device.empty() == p.serial.empty())
    return paramError(r.field("device"), "missing",
                      c.where + ": give exactly one of params.device (id or IPv4 address) and params.serial");
  if (width != cal.width || height != cal.height)
    return paramError(r.field(width != cal.width ? "width" : "height"), "region_mismatch",
                      c.where + ": params width x height " + std::to_string(width) + "x" +
                          std::to_string(height) + " differs from calibration " + std::to_string(cal.width) +
                          "x" + std::to_string(cal.height));
  const int format_bits = p.pixel_format == "Mono8" ? 8 : p.pixel_format == "Mono12" ? 12 : 16;
  p.bit_depth = format_bits;
  if (Status st = r.integer("bit_depth", 8, format_bits, p.bit_depth); !st) return std::move(st).error();
  p.exposure_us = exposure_ms * 1000.0;
  if (r.has("gain")) {
    p.has_gain = true;
    if (Status st = r.number("gain", -1000, 1000, p.gain); !st) return std::move(st).error();
  }
  if (r.has("black_level")) {
    p.has_black_level = true;
    if (Status st = r.number("black_level", -100000, 100000, p.black_level); !st) return std::move(st).error();
  }

  if (trigger.empty())
    return paramError(r.field("trigger"), "missing",
                      c.where + ": params.trigger is required: \"software\", \"line\" or \"action\"");
  p.trigger = trigger == "software" ? TriggerMode::Software
              : trigger == "line"   ? TriggerMode::Line
                                    : TriggerMode::Action;
  if (p.trigger == TriggerMode::Action) {
    for (Status st : {r.u32("device_key", p.action.device_key, true), r.u32("group_key", p.action.group_key, true),
                      r.u32("group_mask", p.action.group_mask, true)})
      if (!st) return std::move(st).error();
    if (p.action.group_mask == 0)
      return paramError(r.field("group_mask"), "bad_value", c.where + ": params.group_mask must not be 0");
  } else {
    for (const char* k : {"device_key", "group_key", "group_mask"})
      if (r.has(k))
        return paramError(r.field(k), "bad_value",
                          c.where + ": params." + k + " applies only to trigger \"action\"");
  }
  p.timestamp = timestamp.empty() || timestamp == "auto" ? TimestampSource::Auto
                : timestamp == "latch"                   ? TimestampSource::Latch
                : timestamp == "host_realtime"           ? TimestampSource::HostRealtime
                                                         : TimestampSource::System;
  return p;
}

Result<SoftwareTriggerParams> parseSoftwareTriggerParams(const DeviceConfig& c) {
  Reader r(c, {"cameras"});
  if (Status st = r.checkShape(); !st) return std::move(st).error();
  SoftwareTriggerParams p;
  const auto it = c.params.find("cameras");
  if (it == c.params.end() || !it->is_array() || it->empty())
    return paramError(r.field("cameras"), "missing",
                      c.where + ": params.cameras must list the aravis camera ids to trigger");
  for (const auto& v : *it) {
    if (!v.is_string() || v.get<std::string>().empty())
      return paramError(r.field("cameras"), "bad_type", c.where + ": params.cameras must hold camera ids");
    p.cameras.push_back(v.get<std::string>());
  }
  return p;
}

Result<ActionTriggerParams> parseActionTriggerParams(const DeviceConfig& c) {
  Reader r(c, {"device_key", "group_key", "group_mask", "destinations", "port", "ack", "ack_timeout_ms"});
  if (Status st = r.checkShape(); !st) return std::move(st).error();
  ActionTriggerParams p;
  for (Status st : {r.u32("device_key", p.keys.device_key, true), r.u32("group_key", p.keys.group_key, true),
                    r.u32("group_mask", p.keys.group_mask, true), r.integer("port", 1, 65535, p.port),
                    r.boolean("ack", p.ack), r.integer("ack_timeout_ms", 1, 1000, p.ack_timeout_ms)})
    if (!st) return std::move(st).error();
  if (p.keys.group_mask == 0)
    return paramError(r.field("group_mask"), "bad_value", c.where + ": params.group_mask must not be 0");
  if (const auto it = c.params.find("destinations"); it != c.params.end()) {
    if (!it->is_array() || it->empty())
      return paramError(r.field("destinations"), "bad_type",
                        c.where + ": params.destinations must list IPv4 addresses");
    p.destinations.clear();
    for (const auto& v : *it) {
      if (!v.is_string())
        return paramError(r.field("destinations"), "bad_type",
                          c.where + ": params.destinations must list IPv4 addresses");
      p.destinations.push_back(v.get<std::string>());
    }
  }
  return p;
}

}  // namespace polarig::drivers::aravis
