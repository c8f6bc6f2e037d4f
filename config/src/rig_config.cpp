#include "polarig/config/rig_config.h"

#include <arpa/inet.h>
#include <grp.h>
#include <netinet/in.h>

#include <cmath>
#include <cstdlib>
#include <fstream>
#include <map>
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

// "0640": an octal mode given as a string (JSON has no octal numbers).
// `must` is what the daemon itself needs (owner read/write, and for
// directories owner search).
mode_t parseMode(Fields& f, const std::string& key, mode_t dflt, mode_t must) {
  char buf[8];
  std::snprintf(buf, sizeof buf, "0%o", static_cast<unsigned>(dflt));
  const std::string text = f.str(key, std::string(buf));
  if (text.size() < 3 || text.size() > 4 || text.find_first_not_of("01234567") != std::string::npos)
    f.fail(key, "must be an octal mode of 3 or 4 digits as a string, e.g. \"" + std::string(buf) + "\" (is \"" +
                    text + "\")");
  const auto mode = static_cast<mode_t>(std::stoul(text, nullptr, 8));
  if ((mode & must) != must) {
    std::snprintf(buf, sizeof buf, "0%o", static_cast<unsigned>(must));
    f.fail(key, "must give the owner at least " + std::string(buf) + " (polarigd reads and rewrites what it stores)");
  }
  if (mode & 0002) f.fail(key, "must not let every local user write (the o+w bit)");
  return mode;
}

gid_t parseGroup(Fields& f, const std::string& key, std::string& name) {
  name = f.str(key, std::string());
  if (name.empty()) return static_cast<gid_t>(-1);
  if (name.find_first_not_of("0123456789") == std::string::npos) return static_cast<gid_t>(std::stoul(name));
  std::vector<char> buf(16384);
  group gr{};
  group* found = nullptr;
  if (::getgrnam_r(name.c_str(), &gr, buf.data(), buf.size(), &found) != 0 || !found)
    f.fail(key, "names no group on this system (\"" + name + "\"); give a group name or a numeric gid");
  return found->gr_gid;
}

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
  if (f.has("distortion")) {
    const json& k = f.raw("distortion");
    if (!k.is_array() || k.size() != 5) f.fail("distortion", "must be [k1, k2, p1, p2, k3] (OpenCV's order)");
    for (std::size_t i = 0; i < 5; ++i) {
      if (!k[i].is_number()) f.fail("distortion", "must be [k1, k2, p1, p2, k3] (OpenCV's order)");
      c.distortion[i] = k[i].get<double>();
    }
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
  o.shots_in_flight = static_cast<std::size_t>(f.integer("shots_in_flight", 2, 1, 64));
  o.light_table = f.boolean("light_table", false);
  o.max_shot_slip_ns = msToNs(f.num("max_shot_slip_ms", 2000.0, 0.0, 3'600'000.0));
  o.max_take_spread_factor = f.num("max_take_spread_factor", 8.0, 0.0, 1000.0);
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

// OpenCV 4.6's predefined ArUco dictionaries and how many markers each holds.
static const std::map<std::string, int>& arucoDictionaries() {
  static const std::map<std::string, int> d = {
      {"DICT_4X4_50", 50},     {"DICT_4X4_100", 100},   {"DICT_4X4_250", 250},   {"DICT_4X4_1000", 1000},
      {"DICT_5X5_50", 50},     {"DICT_5X5_100", 100},   {"DICT_5X5_250", 250},   {"DICT_5X5_1000", 1000},
      {"DICT_6X6_50", 50},     {"DICT_6X6_100", 100},   {"DICT_6X6_250", 250},   {"DICT_6X6_1000", 1000},
      {"DICT_7X7_50", 50},     {"DICT_7X7_100", 100},   {"DICT_7X7_250", 250},   {"DICT_7X7_1000", 1000},
      {"DICT_ARUCO_ORIGINAL", 1024}, {"DICT_APRILTAG_16h5", 30}, {"DICT_APRILTAG_25h9", 35},
      {"DICT_APRILTAG_36h10", 2320}, {"DICT_APRILTAG_36h11", 587}};
  return d;
}

static BoardSpec parseBoard(const json& j, const std::string& source, const std::string& path) {
  Fields f(j, source, path);
  BoardSpec b;
  b.type = f.str("type");
  if (b.type != "charuco") f.fail("type", "must be \"charuco\"");
  b.squares_x = f.integer("squares_x", std::nullopt, 3, 64);
  b.squares_y = f.integer("squares_y", std::nullopt, 3, 64);
  // OpenCV 4.6 lays out a board with an even number of rows unlike 4.5 and
  // 4.7+ (setLegacyPattern): an odd count reads the same everywhere.
  if (b.squares_y % 2 == 0) f.fail("squares_y", "must be odd (OpenCV versions disagree on even-row boards)");
  b.square_m = f.num("square_m", std::nullopt, 1e-4, 2.0);
  b.marker_m = f.num("marker_m", std::nullopt, 1e-4, 2.0);
  if (b.marker_m >= b.square_m) f.fail("marker_m", "must be smaller than square_m");
  b.dictionary = f.str("dictionary");
  const auto it = arucoDictionaries().find(b.dictionary);
  if (it == arucoDictionaries().end())
    f.fail("dictionary", "is not an OpenCV ArUco dictionary name (e.g. DICT_5X5_100)");
  if (b.squares_x * b.squares_y / 2 > it->second)
    f.fail("dictionary", b.dictionary + " holds " + std::to_string(it->second) + " markers; the board needs " +
                             std::to_string(b.squares_x * b.squares_y / 2));
  f.noOthers();
  return b;
}

CaptureProtocol parseProtocol(const json& j, const std::string& source, int led_count) {
  return parseProtocol(j, source, fibonacciSphere(led_count));
}

CaptureProtocol parseProtocol(const json& j, const std::string& source, const std::vector<Vec3>& leds) {
  Fields f(j, source, "");
  CaptureProtocol p;
  const std::string format = f.str("format", std::string("polarig.protocol/1"));
  if (format != "polarig.protocol/1") f.fail("format", "must be \"polarig.protocol/1\"");
  p.name = f.str("name");
  if (!isValidName(p.name)) f.fail("name", "must be 1-64 of [A-Za-z0-9._-], not starting with . or -");
  p.description = f.str("description", std::string());
  // point:N may name an LED of a reference layout instead of the rig's own:
  // each is then the rig LED nearest in direction to LED N of that layout.
  std::vector<Vec3> layout;
  std::string layout_name;
  if (f.has("led_layout")) {
    Fields l(f.raw("led_layout"), source, "led_layout");
    if (l.str("layout") != "fibonacci") l.fail("layout", "must be \"fibonacci\"");
    const int count = l.integer("count", std::nullopt, 1, 100000);
    l.noOthers();
    layout = fibonacciSphere(count);
    layout_name = "the " + std::to_string(count) + "-LED Fibonacci sphere";
  }
  const int led_count = static_cast<int>(leds.size());
  if (!f.has("shots") || !f.raw("shots").is_array() || f.raw("shots").empty())
    f.fail("shots", "must be a non-empty list of {pattern, polarization}");
  const json& shots = f.raw("shots");
  if (shots.size() > 99) f.fail("shots", "at most 99 shots (file names carry two digits)");
  std::map<int, int> chosen;  // rig LED -> layout LED, to refuse two points on one LED
  for (std::size_t i = 0; i < shots.size(); ++i) {
    Fields s(shots[i], source, indexed("shots", i));
    ShotSpec spec;
    const std::string text = s.str("pattern");
    auto pattern = parsePattern(text, layout.empty() ? led_count : static_cast<int>(layout.size()));
    if (!pattern) {
      if (layout.empty())
        s.fail("pattern", pattern.error().message +
                              "; give the LED index of this rig, or add \"led_layout\" to name LEDs of a reference layout");
      s.fail("pattern", pattern.error().message + " (an LED of " + layout_name + ", the protocol's led_layout)");
    }
    spec.pattern = pattern.value();
    if (!layout.empty() && spec.pattern.kind == Pattern::Kind::Point) {
      const Vec3& want = layout[static_cast<std::size_t>(spec.pattern.led)];
      int best = -1;
      double best_dot = -2;
      for (int k = 0; k < led_count; ++k) {
        const Vec3& w = leds[static_cast<std::size_t>(k)];
        const double dot = w[0] * want[0] + w[1] * want[1] + w[2] * want[2];
        if (dot > best_dot) {
          best_dot = dot;
          best = k;
        }
      }
      if (best < 0) s.fail("pattern", "the rig has no LEDs");
      auto [it, fresh] = chosen.emplace(best, spec.pattern.led);
      if (!fresh && it->second != spec.pattern.led)
        s.fail("pattern", text + " and point:" + std::to_string(it->second) + " of " + layout_name +
                              " are both nearest to LED " + std::to_string(best) + " of this rig's " +
                              std::to_string(led_count) + "; give this rig a protocol that names its own LEDs "
                              "(a same-named entry in \"protocols\" replaces this one)");
      spec.pattern = Pattern::point(best);
    }
    auto pol = parsePolarization(s.str("polarization"));
    if (!pol) s.fail("polarization", "must be \"cross\" or \"parallel\"");
    spec.polarization = *pol;
    s.noOthers();
    p.shots.push_back(spec);
  }
  if (f.has("board")) p.board = parseBoard(f.raw("board"), source, "board");
  f.noOthers();
  return p;
}

std::map<std::string, CaptureProtocol> shippedProtocols(int led_count) {
  return shippedProtocols(fibonacciSphere(led_count));
}

std::map<std::string, CaptureProtocol> shippedProtocols(const std::vector<Vec3>& leds) {
  std::map<std::string, CaptureProtocol> out;
  for (const EmbeddedFile& e : embeddedFiles()) {
    if (e.name == "rig.sim.json") continue;
    const std::string source = "<shipped protocol " + std::string(e.name) + ">";
    try {
      CaptureProtocol p = parseProtocol(parseJsonText(std::string(e.text), source), source, leds);
      out[p.name] = p;
    } catch (const ConfigError&) {
      // A shipped protocol this rig cannot light (fewer LEDs than it has
      // points) is left out, not a reason to refuse the rig; naming it as
      // the default or in capture.start then says it is unknown.
    }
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
    rig.storage.file_mode = parseMode(s, "file_mode", 0640, 0600);
    rig.storage.dir_mode = parseMode(s, "dir_mode", 0750, 0700);
    rig.storage.group = parseGroup(s, "group", rig.storage.group_name);
    s.noOthers();
  } else {
    rig.storage.root = expandHome("~/polarig-data", base_dir);
  }

  if (top.has("server")) {
    Fields s(top.raw("server"), source, "server");
    rig.server.socket = s.str("socket", std::string());
    if (!rig.server.socket.empty()) rig.server.socket = expandHome(rig.server.socket, base_dir).string();
    if (const auto tcp = s.str("tcp", std::string()); !tcp.empty())
      rig.server.tcp = parseListenAddress(tcp, source, "server.tcp");
    if (const auto http = s.str("http", std::string()); !http.empty())
      rig.server.http = parseListenAddress(http, source, "server.http");
    if (const auto dir = s.str("console_dir", std::string()); !dir.empty())
      rig.server.console_dir = expandHome(dir, base_dir);
    rig.server.login_timeout_s = s.num("login_timeout_s", 10.0, 0.1, 3600.0);
    rig.server.max_connections = static_cast<std::size_t>(s.integer("max_connections", 128, 1, 10'000));
    rig.server.event_buffer = static_cast<std::size_t>(s.integer("event_buffer", 1024, 16, 1'000'000));
    rig.server.io_nice = static_cast<int>(s.integer("io_nice", rig.server.io_nice, -20, 19));
    s.noOthers();
  }
  if (top.has("auth")) {
    Fields a(top.raw("auth"), source, "auth");
    if (const auto file = a.str("tokens_file", std::string()); !file.empty())
      rig.auth.tokens_file = expandHome(file, base_dir);
    a.noOthers();
  }

  if (top.has("sequencer")) {
    Fields s(top.raw("sequencer"), source, "sequencer");
    rig.sequencer = parseSequencer(s);
  }

  if (top.has("links")) {
    Fields s(top.raw("links"), source, "links");
    auto& l = rig.links;
    l.poll_ns = msToNs(s.num("poll_ms", nsToMs(l.poll_ns), 1.0, 60'000.0));
    l.first_retry_ns = msToNs(s.num("first_retry_ms", nsToMs(l.first_retry_ns), 1.0, 600'000.0));
    l.max_retry_ns = msToNs(s.num("max_retry_ms", nsToMs(l.max_retry_ns), 1.0, 3'600'000.0));
    if (l.first_retry_ns < l.poll_ns) s.fail("first_retry_ms", "must be at least poll_ms");
    if (l.max_retry_ns < l.first_retry_ns) s.fail("max_retry_ms", "must be at least first_retry_ms");
    s.noOthers();
  }

  rig.protocols = shippedProtocols(rig.leds);
  if (top.has("protocols")) {
    const json& list = top.raw("protocols");
    if (!list.is_array()) top.fail("protocols", "must be a list of protocol files or objects");
    for (std::size_t i = 0; i < list.size(); ++i) {
      const std::string field = indexed("protocols", i);
      CaptureProtocol p;
      if (list[i].is_string()) {
        const fs::path file = expandHome(list[i].get<std::string>(), base_dir);
        p = parseProtocol(parseJsonText(readText(file, field), file.string()), file.string(), rig.leds);
      } else {
        p = parseProtocol(list[i], source + ": " + field, rig.leds);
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
    // The sim World reads the rest itself; a misspelt shape must not pass silently.
    if (rig.sim.contains("head")) {
      const json& h = rig.sim.at("head");
      if (!h.is_object()) top.fail("sim.head", "must be an object");
      if (h.contains("shape") && !(h.at("shape") == "face" || h.at("shape") == "ellipsoid"))
        top.fail("sim.head.shape", "must be \"face\" or \"ellipsoid\"");
      if (h.contains("supersample") &&
          !(h.at("supersample").is_number_integer() && h.at("supersample") >= 0 && h.at("supersample") <= 8))
        top.fail("sim.head.supersample", "must be an integer 0..8");
    }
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
    rig.reconstruction_runner = r.str("runner", std::string("local"));
    if (rig.reconstruction_runner != "local" && rig.reconstruction_runner != "slurm")
      r.fail("runner", "must be \"local\" or \"slurm\"");
    if (r.has("slurm")) {
      Fields s(r.raw("slurm"), source, "reconstruction.slurm");
      SlurmOptions& o = rig.slurm;
      o.partition = s.str("partition", std::string());
      o.account = s.str("account", std::string());
      o.time_limit = s.str("time_limit", o.time_limit);
      o.mem = s.str("mem", std::string());
      o.cpus_per_task = static_cast<int>(s.integer("cpus_per_task", 2, 1, 256));
      if (s.has("extra_args")) {
        const json& a = s.raw("extra_args");
        if (!a.is_array()) s.fail("extra_args", "must be a list of strings");
        for (const auto& v : a) {
          if (!v.is_string()) s.fail("extra_args", "must be a list of strings");
          o.extra_args.push_back(v.get<std::string>());
        }
      }
      o.max_retries = static_cast<int>(s.integer("max_retries", 2, 0, 20));
      o.poll_interval_s = s.num("poll_interval_s", 2.0, 0.1, 600.0);
      o.polarig_command = s.str("polarig_command", o.polarig_command);
      o.bin_dir = s.str("bin_dir", std::string());
      o.probe_timeout_s = s.num("probe_timeout_s", 300.0, 1.0, 86400.0);
      s.noOthers();
    }
    if (r.has("geometry")) {
      Fields g(r.raw("geometry"), source, "reconstruction.geometry");
      if (g.has("pairs")) {
        const json& pairs = g.raw("pairs");
        if (!pairs.is_array()) g.fail("pairs", "must be a list of [reference, other] camera id pairs");
        std::set<std::pair<std::string, std::string>> seen;
        for (std::size_t i = 0; i < pairs.size(); ++i) {
          const std::string field = indexed("pairs", i);
          const json& p = pairs[i];
          if (!p.is_array() || p.size() != 2 || !p[0].is_string() || !p[1].is_string())
            g.fail(field, "must be [reference, other]: two camera ids");
          const std::string a = p[0].get<std::string>(), b = p[1].get<std::string>();
          for (const std::string& id : {a, b}) {
            bool camera = false;
            for (const auto& d : rig.devices) camera = camera || (d.id == id && d.kind == drivers::DeviceKind::Camera);
            if (!camera) g.fail(field, "names \"" + id + "\", which is not a camera of this rig");
          }
          if (a == b) g.fail(field, "pairs camera " + a + " with itself");
          if (!seen.insert({std::min(a, b), std::max(a, b)}).second)
            g.fail(field, "pairs " + a + " and " + b + " a second time");
          rig.geometry_pairs.emplace_back(a, b);
        }
      }
      g.noOthers();
    }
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
  // The take thread holds the frames of every shot in flight plus the one
  // being matched; the rest of a camera's pool is what storage may lag by.
  for (std::size_t i = 0; i < rig.devices.size(); ++i) {
    const drivers::DeviceConfig& d = rig.devices[i];
    if (d.kind == drivers::DeviceKind::Camera && d.pool_frames < rig.sequencer.shots_in_flight + 2)
      top.fail(indexed("devices", i) + ".buffer_pool_frames",
               "camera " + d.id + " has " + std::to_string(d.pool_frames) +
                   " frame buffers; sequencer.shots_in_flight " + std::to_string(rig.sequencer.shots_in_flight) +
                   " needs at least " + std::to_string(rig.sequencer.shots_in_flight + 2));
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

ListenAddress parseListenAddress(const std::string& text, const std::string& source, const std::string& field) {
  auto bad = [&](const std::string& why) -> ListenAddress {
    throw ConfigError(source, field,
                      "\"" + text + "\" " + why +
                          " (\"127.0.0.1:7611\", \"[::1]:7611\", \"7611\" for loopback, \":7611\" for every interface)");
  };
  ListenAddress a;
  a.field = field;
  std::string host, port;
  if (text.find(':') == std::string::npos) {
    host = "127.0.0.1";  // a bare port stays on this machine
    port = text;
  } else if (text.front() == '[') {
    const auto close = text.find(']');
    if (close == std::string::npos || close + 1 >= text.size() || text[close + 1] != ':')
      return bad("is not [IPv6]:PORT");
    host = text.substr(1, close - 1);
    port = text.substr(close + 2);
    in6_addr v6{};
    if (::inet_pton(AF_INET6, host.c_str(), &v6) != 1) return bad("has no IPv6 address in its brackets");
  } else {
    const auto colon = text.rfind(':');
    if (text.find(':') != colon) return bad("is an IPv6 address without brackets");
    host = text.substr(0, colon);
    port = text.substr(colon + 1);
    if (host.empty()) host = "0.0.0.0";  // said explicitly: every interface
    if (host == "localhost") host = "127.0.0.1";
    in_addr v4{};
    if (::inet_pton(AF_INET, host.c_str(), &v4) != 1) return bad("does not start with an IP address (host names are not resolved)");
  }
  if (port.empty() || port.size() > 5 || port.find_first_not_of("0123456789") != std::string::npos)
    return bad("has no port number");
  const int p = std::stoi(port);
  if (p > 65535) return bad("has a port over 65535");
  a.host = host;
  a.port = p;
  return a;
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
