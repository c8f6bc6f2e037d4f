#include "polarig/config/rig_config.h"

#include <cmath>
#include <cstdlib>
#include <fstream>
#include <set>
#include <sstream>

#include "embedded.h"
#include "polarig/common/files.h"

namespace polarig::config {

namespace fs = std::filesystem;
using nlohmann::json;

namespace {

// Reads one JSON object, remembering where it sits ("devices[2].calibration")
// so that every error names the file and the field, and rejecting keys it does
// not know (a typo in a rig config should not be silently ignored).
class Fields {
 public:
  Fields(const json& j, std::string source, std::string path)
      : j_(j), source_(std::move(source)), path_(std::move(path)) {
    if (!j_.is_object()) fail("", "must be an object");
  }

  [[noreturn]] void fail(const std::string& key, const std::string& what) const {
    throw ConfigError(source_, field(key), what);
  }
  std::string field(const std::string& key) const {
    if (key.empty()) return path_.empty() ? "(top level)" : path_;
    return path_.empty() ? key : path_ + "." + key;
  }
  bool has(const std::string& key) {
    seen_.insert(key);
    return j_.contains(key) && !j_.at(key).is_null();
  }
  const json& raw(const std::string& key) {
    seen_.insert(key);
    return j_.at(key);
  }

  std::string str(const std::string& key, const std::optional<std::string>& dflt = std::nullopt) {
    if (!has(key)) {
      if (dflt) return *dflt;
      fail(key, "is required");
    }
    if (!j_.at(key).is_string()) fail(key, "must be a string");
    return j_.at(key).get<std::string>();
  }
  double num(const std::string& key, std::optional<double> dflt = std::nullopt,
             double lo = -1e300, double hi = 1e300) {
    if (!has(key)) {
      if (dflt) return *dflt;
      fail(key, "is required");
    }
    if (!j_.at(key).is_number()) fail(key, "must be a number");
    const double v = j_.at(key).get<double>();
    if (!std::isfinite(v) || v < lo || v > hi) {
      std::ostringstream s;
      s << "must be between " << lo << " and " << hi << " (is " << v << ")";
      fail(key, s.str());
    }
    return v;
  }
  int integer(const std::string& key, std::optional<int> dflt, int lo, int hi) {
    const double v = num(key, dflt ? std::optional<double>(*dflt) : std::nullopt, lo, hi);
    if (v != std::floor(v)) fail(key, "must be a whole number");
    return static_cast<int>(v);
  }
  bool boolean(const std::string& key, bool dflt) {
    if (!has(key)) return dflt;
    if (!j_.at(key).is_boolean()) fail(key, "must be true or false");
    return j_.at(key).get<bool>();
  }
  // Call last: any key not read is an error.
  void noOthers() const {
    for (auto it = j_.begin(); it != j_.end(); ++it)
      if (!seen_.count(it.key())) fail(it.key(), "is not a known field");
  }
  const std::string& source() const { return source_; }

 private:
  const json& j_;
  std::string source_;
  std::string path_;
  std::set<std::string> seen_;
};

std::string indexed(const std::string& path, std::size_t i) {
  return path + "[" + std::to_string(i) + "]";
}

fs::path expandHome(const std::string& p, const fs::path& base_dir) {
  if (p == "~" || p.rfind("~/", 0) == 0) {
    const char* home = std::getenv("HOME");
    return fs::path(home && *home ? home : "/root") / p.substr(p.size() > 1 ? 2 : 1);
  }
  fs::path path(p);
  if (path.is_relative()) path = base_dir / path;
  return path.lexically_normal();
}

Vec3 unitVector(const json& v, const Fields& parent, const std::string& field) {
  if (!v.is_array() || v.size() != 3 || !v[0].is_number() || !v[1].is_number() || !v[2].is_number())
    parent.fail(field, "must be [x, y, z]");
  Vec3 w{v[0].get<double>(), v[1].get<double>(), v[2].get<double>()};
  const double n = std::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
  if (n < 1e-9) parent.fail(field, "must not be the zero vector");
  for (double& c : w) c /= n;
  return w;
}

std::vector<Vec3> parseLeds(Fields& top) {
  if (!top.has("leds")) top.fail("leds", "is required (a list of [x, y, z] or {\"layout\": \"fibonacci\", \"count\": N})");
  const json& j = top.raw("leds");
  if (j.is_array()) {
    std::vector<Vec3> out;
    for (std::size_t i = 0; i < j.size(); ++i) out.push_back(unitVector(j[i], top, indexed("leds", i)));
    if (out.empty()) top.fail("leds", "must list at least one LED");
    return out;
  }
  Fields f(j, top.source(), "leds");
  const std::string layout = f.str("layout");
  if (layout != "fibonacci") f.fail("layout", "must be \"fibonacci\" (or give \"leds\" as a list)");
  const int count = f.integer("count", std::nullopt, 1, 100000);
  f.noOthers();
  return fibonacciSphere(count);
}

drivers::DeviceKind parseKind(Fields& f) {
  const std::string k = f.str("kind");
  if (k == "camera") return drivers::DeviceKind::Camera;
  if (k == "light") return drivers::DeviceKind::Light;
  if (k == "polarizer") return drivers::DeviceKind::Polarizer;
  if (k == "trigger") return drivers::DeviceKind::Trigger;
  f.fail("kind", "must be camera, light, polarizer or trigger (is \"" + k + "\")");
}

drivers::CameraCalibration parseCalibration(const json& j, const std::string& source,
                                            const std::string& path) {
  Fields f(j, source, path);
  drivers::CameraCalibration c;
  c.width = f.integer("width", std::nullopt, 1, 65536);
  c.height = f.integer("height", std::nullopt, 1, 65536);
  c.fx = f.num("fx", std::nullopt, 1e-6);
  c.fy = f.num("fy", std::nullopt, 1e-6);
  c.cx = f.num("cx", c.width / 2.0 - 0.5);
  c.cy = f.num("cy", c.height / 2.0 - 0.5);
  if (f.has("rotation")) {
    const json& r = f.raw("rotation");
    if (!r.is_array() || r.size() != 9) f.fail("rotation", "must be 9 numbers, row-major");
    for (std::size_t i = 0; i < 9; ++i) {
      if (!r[i].is_number()) f.fail("rotation", "must be 9 numbers, row-major");
      c.rotation[i] = r[i].get<double>();
    }
    // R must be a rotation: orthonormal rows, determinant +1.
    const auto& m = c.rotation;
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        double dot = 0;
        for (int k = 0; k < 3; ++k) dot += m[static_cast<std::size_t>(a * 3 + k)] * m[static_cast<std::size_t>(b * 3 + k)];
        if (std::abs(dot - (a == b ? 1.0 : 0.0)) > 1e-6) f.fail("rotation", "is not orthonormal");
      }
    const double det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) +
                       m[2] * (m[3] * m[7] - m[4] * m[6]);
    if (det < 0) f.fail("rotation", "has determinant -1 (a reflection, not a rotation)");
  }
  if (f.has("translation")) {
    const json& t = f.raw("translation");
    if (!t.is_array() || t.size() != 3) f.fail("translation", "must be [tx, ty, tz] in metres");
    for (std::size_t i = 0; i < 3; ++i) {
      if (!t[i].is_number()) f.fail("translation", "must be [tx, ty, tz] in metres");
      c.translation[i] = t[i].get<double>();
    }
  }
  f.noOthers();
  return c;
}

drivers::DeviceConfig parseDevice(const json& j, const std::string& source, const std::string& path) {
  Fields f(j, source, path);
  drivers::DeviceConfig d;
  d.where = source + ": " + path;
  d.id = f.str("id");
  if (!isValidName(d.id)) f.fail("id", "must be 1-64 of [A-Za-z0-9._-], not starting with . or -");
  d.kind = parseKind(f);
  d.backend = f.str("backend");
  d.timing.latency_ns = msToNs(f.num("latency_ms", 0.0, 0.0, 60'000.0));
  d.timing.timeout_ns = msToNs(f.num("timeout_ms", 100.0, 0.0, 600'000.0));
  if (f.has("params")) {
    d.params = f.raw("params");
    if (!d.params.is_object()) f.fail("params", "must be an object");
  }
  if (d.kind == drivers::DeviceKind::Camera) {
    if (!f.has("calibration")) f.fail("calibration", "is required for a camera");
    d.calibration = parseCalibration(f.raw("calibration"), source, f.field("calibration"));
    d.pool_frames = static_cast<std::size_t>(f.integer("buffer_pool_frames", 8, 2, 4096));
  }
  f.noOthers();
  return d;
}

sequencer::SequencerOptions parseSequencer(Fields& f) {
  sequencer::SequencerOptions o;
  const std::string scope = f.str("retry_scope", std::string("shot"));
  if (scope == "shot")
    o.retry_scope = sequencer::RetryScope::Shot;
  else if (scope == "take")
    o.retry_scope = sequencer::RetryScope::Take;
  else
    f.fail("retry_scope", "must be \"shot\" or \"take\"");
  o.max_retries = f.integer("max_retries", 3, 0, 100);
  o.frame_timeout_ns = msToNs(f.num("frame_timeout_ms", 200.0, 1.0, 60'000.0));
  o.poll_interval_ns = static_cast<TimeNs>(f.num("poll_interval_us", 200.0, 10.0, 100'000.0) * 1e3);
  o.frame_inbox = static_cast<std::size_t>(f.integer("frame_inbox", 64, 4, 100000));
  o.light_table = f.boolean("light_table", false);
  f.noOthers();
  return o;
}

json parseJsonText(const std::string& text, const std::string& source) {
  try {
    return json::parse(text);
  } catch (const json::parse_error& e) {
    throw ConfigError(source, "(syntax)", std::string("not valid JSON: ") + e.what());
  }
}

std::string readText(const fs::path& file, const std::string& field) {
  std::ifstream in(file, std::ios::binary);
  if (!in) throw ConfigError(file.string(), field, "cannot read the file");
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

}  // namespace

std::vector<Vec3> fibonacciSphere(int count) {
  std::vector<Vec3> out;
  const double golden = M_PI * (3.0 - std::sqrt(5.0));
  for (int i = 0; i < count; ++i) {
    const double y = 1.0 - 2.0 * (i + 0.5) / count;
    const double r = std::sqrt(std::max(0.0, 1.0 - y * y));
    const double th = golden * i;
    out.push_back({r * std::cos(th), y, r * std::sin(th)});
  }
  return out;
}

CaptureProtocol parseProtocol(const json& j, const std::string& source, int led_count) {
  Fields f(j, source, "");
  CaptureProtocol p;
  const std::string format = f.str("format", std::string("polarig.protocol/1"));
  if (format != "polarig.protocol/1") f.fail("format", "must be \"polarig.protocol/1\"");
  p.name = f.str("name");
  if (!isValidName(p.name)) f.fail("name", "must be 1-64 of [A-Za-z0-9._-], not starting with . or -");
  p.description = f.str("description", std::string());
  if (!f.has("shots") || !f.raw("shots").is_array() || f.raw("shots").empty())
    f.fail("shots", "must be a non-empty list of {pattern, polarization}");
  const json& shots = f.raw("shots");
  if (shots.size() > 99) f.fail("shots", "at most 99 shots (file names carry two digits)");
  for (std::size_t i = 0; i < shots.size(); ++i) {
    Fields s(shots[i], source, indexed("shots", i));
    ShotSpec spec;
    auto pattern = parsePattern(s.str("pattern"), led_count);
    if (!pattern) s.fail("pattern", pattern.error().message);
    spec.pattern = pattern.value();
    auto pol = parsePolarization(s.str("polarization"));
    if (!pol) s.fail("polarization", "must be \"cross\" or \"parallel\"");
    spec.polarization = *pol;
    s.noOthers();
    p.shots.push_back(spec);
  }
  f.noOthers();
  return p;
}

std::map<std::string, CaptureProtocol> shippedProtocols(int led_count) {
  std::map<std::string, CaptureProtocol> out;
  for (const EmbeddedFile& e : embeddedFiles()) {
    if (e.name == "rig.sim.json") continue;
    const std::string source = "<shipped protocol " + std::string(e.name) + ">";
    CaptureProtocol p = parseProtocol(parseJsonText(std::string(e.text), source), source, led_count);
    out[p.name] = p;
  }
  return out;
}

RigConfig parseRig(const std::string& text, const std::string& source, const fs::path& base_dir) {
  const json j = parseJsonText(text, source);
  Fields top(j, source, "");
  RigConfig rig;
  rig.source = source;
  const std::string format = top.str("format", std::string("polarig.rig/1"));
  if (format != "polarig.rig/1") top.fail("format", "must be \"polarig.rig/1\"");
  rig.name = top.str("name");
  top.str("description", std::string());
  rig.leds = parseLeds(top);

  if (!top.has("devices") || !top.raw("devices").is_array())
    top.fail("devices", "must be a list of devices");
  const json& devices = top.raw("devices");
  for (std::size_t i = 0; i < devices.size(); ++i)
    rig.devices.push_back(parseDevice(devices[i], source, indexed("devices", i)));

  if (top.has("storage")) {
    Fields s(top.raw("storage"), source, "storage");
    rig.storage.root = expandHome(s.str("root"), base_dir);
    rig.storage.frame_format = s.str("frame_format", std::string("pgm"));
    if (rig.storage.frame_format != "pgm" && rig.storage.frame_format != "png" &&
        rig.storage.frame_format != "tiff")
      s.fail("frame_format", "must be pgm, png or tiff");
    rig.storage.writer_threads = s.integer("writer_threads", 2, 1, 64);
    rig.storage.sync = s.boolean("sync", true);
    s.noOthers();
  } else {
    rig.storage.root = expandHome("~/polarig-data", base_dir);
  }

  if (top.has("server")) {
    Fields s(top.raw("server"), source, "server");
    rig.server.socket = s.str("socket", std::string());
    if (!rig.server.socket.empty()) rig.server.socket = expandHome(rig.server.socket, base_dir).string();
    rig.server.tcp = s.str("tcp", std::string());
    rig.server.event_buffer = static_cast<std::size_t>(s.integer("event_buffer", 1024, 16, 1'000'000));
    s.noOthers();
  }

  if (top.has("sequencer")) {
    Fields s(top.raw("sequencer"), source, "sequencer");
    rig.sequencer = parseSequencer(s);
  }

  const int led_count = static_cast<int>(rig.leds.size());
  rig.protocols = shippedProtocols(led_count);
  if (top.has("protocols")) {
    const json& list = top.raw("protocols");
    if (!list.is_array()) top.fail("protocols", "must be a list of protocol files or objects");
    for (std::size_t i = 0; i < list.size(); ++i) {
      const std::string field = indexed("protocols", i);
      CaptureProtocol p;
      if (list[i].is_string()) {
        const fs::path file = expandHome(list[i].get<std::string>(), base_dir);
        p = parseProtocol(parseJsonText(readText(file, field), file.string()), file.string(), led_count);
      } else {
        p = parseProtocol(list[i], source + ": " + field, led_count);
      }
      rig.protocols[p.name] = p;
    }
  }
  rig.default_protocol = top.str("default_protocol", std::string("polarized-gradient-15"));
  if (!rig.protocols.count(rig.default_protocol))
    top.fail("default_protocol", "names no known protocol (\"" + rig.default_protocol + "\")");

  if (top.has("sim")) {
    rig.sim = top.raw("sim");
    if (!rig.sim.is_object()) top.fail("sim", "must be an object");
  }
  if (top.has("reconstruction")) {
    Fields r(top.raw("reconstruction"), source, "reconstruction");
    rig.motion_retake_threshold = r.num("motion_retake_threshold", 0.02, 0.0, 10.0);
    rig.reconstruct_after_take = r.boolean("after_take", true);
    rig.reconstruction_queue = static_cast<std::size_t>(r.integer("queue", 4, 1, 1000));
    if (r.has("diffuse_normal_sigma_px"))
      rig.diffuse_normal_sigma_px = r.num("diffuse_normal_sigma_px", 0.0, 0.0, 20.0);
    if (r.has("specular_normal_sigma_px"))
      rig.specular_normal_sigma_px = r.num("specular_normal_sigma_px", 0.0, 0.0, 20.0);
    r.noOthers();
  }
  if (top.has("calibration")) {
    rig.calibration_file = expandHome(top.str("calibration"), base_dir);
    std::error_code ec;
    if (!fs::is_regular_file(rig.calibration_file, ec))
      top.fail("calibration", "names no file (" + rig.calibration_file.string() + ")");
  }
  top.noOthers();

  // Roles the sequencer needs; Rig::build checks the same, but here the error
  // can name the file.
  for (auto kind : {drivers::DeviceKind::Camera, drivers::DeviceKind::Light,
                    drivers::DeviceKind::Polarizer, drivers::DeviceKind::Trigger}) {
    bool found = false;
    for (const auto& d : rig.devices) found = found || d.kind == kind;
    if (!found) top.fail("devices", "has no " + drivers::toString(kind));
  }
  // A UVC camera has no trigger input: it learns pulse times only from the
  // "v4l2_software" trigger (docs/backends/v4l2.md), so any other trigger
  // would leave it delivering nothing.
  const drivers::DeviceConfig* trigger = nullptr;
  for (const auto& d : rig.devices)
    if (d.kind == drivers::DeviceKind::Trigger) trigger = &d;
  for (std::size_t i = 0; i < rig.devices.size(); ++i)
    if (rig.devices[i].backend == "v4l2" && trigger && trigger->backend != "v4l2_software")
      top.fail(indexed("devices", i) + ".backend",
               "camera " + rig.devices[i].id + " is a v4l2 camera, which needs the trigger back end "
               "\"v4l2_software\" (the rig's trigger " + trigger->id + " is \"" + trigger->backend + "\")");
  return rig;
}

RigConfig loadEmbeddedRig() {
  for (const EmbeddedFile& e : embeddedFiles())
    if (e.name == "rig.sim.json")
      return parseRig(std::string(e.text), "<embedded sim rig>", fs::current_path());
  throw ConfigError("<embedded sim rig>", "(missing)", "not compiled in");
}

RigConfig loadRigFile(const fs::path& file) {
  const fs::path abs = fs::absolute(file);
  return parseRig(readText(abs, "(file)"), abs.string(), abs.parent_path());
}

}  // namespace polarig::config
