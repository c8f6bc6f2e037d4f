// reconstructTake: take.json and frames in, recon/<camera>/ out, all or nothing.
#include <stdio.h>  // renameat2
#include <fcntl.h>
#include <stdlib.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <cmath>
#include <cstring>
#include <fstream>
#include <functional>
#include <optional>
#include <map>
#include <mutex>
#include <thread>
#include <type_traits>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "polarig/common/files.h"
#include "map_io.h"
#include "staged.h"
#include "polarig/reconstruction/reconstruct.h"

namespace polarig::reconstruction {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

double nowMs() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

Error badManifest(const std::string& msg) { return paramError("take.json", "bad_manifest", "take.json: " + msg); }

std::string shotLabel(int index, const std::string& pattern, const std::string& pol) {
  return "shot " + std::to_string(index) + " (" + pattern + "/" + pol + ")";
}

struct FrameRef {
  int index = 0;
  Pattern pattern;
  Polarization polarization = Polarization::Cross;
  std::string file;  // relative to the take directory
};

struct TakeInputs {
  json manifest;
  std::vector<Vec3> leds;
  std::vector<CameraInfo> cameras;
  std::map<std::string, std::vector<FrameRef>> frames;  // per camera, in the order taken
};

Result<double> num(const json& j, const char* key, const std::string& where) {
  if (!j.is_object() || !j.contains(key) || !j.at(key).is_number())
    return badManifest(where + "." + key + " is missing or not a number");
  return j.at(key).get<double>();
}

// An optional field: absent or null gives `dflt`; any other type than T's is
// a bad manifest naming the field. (json::value() would throw instead, and
// nothing above reconstructTake catches: the daemon's worker would die.)
template <typename T>
Result<T> optionalField(const json& j, const char* key, T dflt, const std::string& where) {
  auto it = j.find(key);
  if (it == j.end() || it->is_null()) return dflt;
  bool ok = false;
  if constexpr (std::is_same_v<T, bool>) ok = it->is_boolean();
  else if constexpr (std::is_same_v<T, std::string>) ok = it->is_string();
  else ok = it->is_number();
  if (!ok) return badManifest(where + "." + key + " has the wrong type");
  return it->get<T>();
}

// A string field for the record, or "" when absent or not a string.
std::string textOr(const json& j, const char* key) {
  auto r = optionalField(j.is_object() ? j : json::object(), key, std::string(), "");
  return r ? r.value() : std::string();
}

Result<CameraInfo> parseCamera(const json& c, std::size_t i) {
  const std::string where = "cameras[" + std::to_string(i) + "]";
  CameraInfo cam;
  if (!c.is_object() || !c.contains("id") || !c.at("id").is_string()) return badManifest(where + ".id is missing");
  cam.id = c.at("id").get<std::string>();
  if (!isValidName(cam.id)) return badManifest(where + ".id \"" + cam.id + "\" is not a valid name");
  auto w = num(c, "width", where), h = num(c, "height", where);
  if (!w) return std::move(w).error();
  if (!h) return std::move(h).error();
  // Range first: converting an out-of-range double to int is undefined.
  if (!(w.value() >= 1 && w.value() <= 65536 && h.value() >= 1 && h.value() <= 65536))
    return badManifest(where + ": width and height must be 1..65536");
  cam.width = static_cast<int>(w.value());
  cam.height = static_cast<int>(h.value());
  auto bit_depth = optionalField(c, "bit_depth", 16.0, where);
  if (!bit_depth) return std::move(bit_depth).error();
  if (!(bit_depth.value() >= 1 && bit_depth.value() <= 16)) return badManifest(where + ".bit_depth must be 1..16");
  cam.bit_depth = static_cast<int>(bit_depth.value());
  auto black_level = optionalField(c, "black_level", 0.0, where);
  if (!black_level) return std::move(black_level).error();
  cam.black_level = black_level.value();
  if (!c.contains("intrinsics")) return badManifest(where + ".intrinsics is missing");
  const json& in = c.at("intrinsics");
  const std::string iw = where + ".intrinsics";
  for (auto [key, out] : {std::pair{"fx", &cam.fx}, {"fy", &cam.fy}, {"cx", &cam.cx}, {"cy", &cam.cy}}) {
    auto v = num(in, key, iw);
    if (!v) return std::move(v).error();
    *out = v.value();
  }
  if (cam.fx <= 0 || cam.fy <= 0) return badManifest(iw + ": fx and fy must be positive");
  const json& r = c.value("rotation", json());
  const json& t = c.value("translation", json());
  if (!r.is_array() || r.size() != 9) return badManifest(where + ".rotation must hold 9 numbers");
  if (!t.is_array() || t.size() != 3) return badManifest(where + ".translation must hold 3 numbers");
  for (std::size_t k = 0; k < 9; ++k) {
    if (!r[k].is_number()) return badManifest(where + ".rotation must hold 9 numbers");
    cam.rotation[k] = r[k].get<double>();
  }
  for (std::size_t k = 0; k < 3; ++k) {
    if (!t[k].is_number()) return badManifest(where + ".translation must hold 3 numbers");
    cam.translation[k] = t[k].get<double>();
  }
  if (c.contains("distortion")) {  // SESSION_FORMAT.md 1.1: absent means none
    const json& d = c.at("distortion");
    if (!d.is_array() || d.size() != 5) return badManifest(where + ".distortion must hold 5 numbers (k1 k2 p1 p2 k3)");
    for (std::size_t k = 0; k < 5; ++k) {
      if (!d[k].is_number()) return badManifest(where + ".distortion must hold 5 numbers (k1 k2 p1 p2 k3)");
      cam.distortion[k] = d[k].get<double>();
    }
  }
  return cam;
}

Result<TakeInputs> readTake(const fs::path& dir, const ReconOptions& opt) {
  TakeInputs in;
  const fs::path mpath = dir / "take.json";
  std::error_code ec;
  if (!fs::exists(mpath, ec))
    return makeError(ErrorCode::NotFound, "not_found", mpath.string() + ": no such file (not a take directory)");
  auto text = readFile(mpath);
  if (!text) return std::move(text).error();
  in.manifest = json::parse(text.value(), nullptr, false);
  if (in.manifest.is_discarded() || !in.manifest.is_object()) return badManifest("not a JSON object");
  const json& m = in.manifest;

  const json leds = m.value("leds", json::array());
  if (!leds.is_array()) return badManifest("leds must be an array");
  for (std::size_t i = 0; i < leds.size(); ++i) {
    const json& l = leds[i];
    if (!l.is_array() || l.size() != 3 || !l[0].is_number() || !l[1].is_number() || !l[2].is_number())
      return badManifest("leds[" + std::to_string(i) + "] must be [x, y, z]");
    in.leds.push_back({l[0].get<double>(), l[1].get<double>(), l[2].get<double>()});
  }
  const int led_count = static_cast<int>(in.leds.size());

  const json cams = m.value("cameras", json::array());
  if (!cams.is_array() || cams.empty()) return badManifest("cameras is missing or empty");
  for (std::size_t i = 0; i < cams.size(); ++i) {
    auto c = parseCamera(cams[i], i);
    if (!c) return std::move(c).error();
    if (!opt.camera || *opt.camera == c.value().id) in.cameras.push_back(std::move(c.value()));
  }
  if (in.cameras.empty())
    return makeError(ErrorCode::NotFound, "unknown_camera", "camera " + *opt.camera + " is not in take.json");

  // The shots taken, superseded re-shoots skipped; patterns must parse.
  const json shots = m.value("shots", json::array());
  if (!shots.is_array()) return badManifest("shots must be an array");
  struct Taken {
    int index;
    Pattern pattern;
    Polarization pol;
    json frames;
  };
  std::vector<Taken> taken;
  for (std::size_t i = 0; i < shots.size(); ++i) {
    const json& s = shots[i];
    const std::string where = "take.json shots[" + std::to_string(i) + "]";
    if (!s.is_object()) return paramError("shots", "bad_manifest", where + " is not an object");
    auto superseded = optionalField(s, "superseded", false, where);
    auto pattern_name = optionalField(s, "pattern", std::string(), where);
    auto pol_name = optionalField(s, "polarization", std::string(), where);
    if (!superseded) return paramError("shots", "bad_manifest", superseded.error().message);
    if (!pattern_name) return paramError("shots", "bad_manifest", pattern_name.error().message);
    if (!pol_name) return paramError("shots", "bad_manifest", pol_name.error().message);
    if (superseded.value()) continue;
    const std::string pname = pattern_name.value();
    auto pat = parsePattern(pname, led_count);
    if (!pat) return paramError("shots", "unknown_pattern", "unknown pattern '" + pname + "' in " + where);
    const std::string polname = pol_name.value();
    auto pol = parsePolarization(polname);
    if (!pol) return paramError("shots", "unknown_polarization", "unknown polarization '" + polname + "' in " + where);
    if (!s.contains("index") || !s.at("index").is_number_integer())
      return paramError("shots", "bad_manifest", where + ".index is missing");
    taken.push_back({s.at("index").get<int>(), pat.value(), *pol, s.value("frames", json::array())});
  }

  // What should be there: the protocol's shots when take.json names them.
  std::vector<std::pair<int, std::pair<std::string, std::string>>> expected;
  const json proto = m.value("protocol", json::object());
  if (proto.is_object() && proto.contains("shots") && proto.at("shots").is_array()) {
    const json& ps = proto.at("shots");
    for (std::size_t i = 0; i < ps.size(); ++i) {
      const std::string where = "protocol.shots[" + std::to_string(i) + "]";
      if (!ps[i].is_object()) return badManifest(where + " is not an object");
      auto pattern_name = optionalField(ps[i], "pattern", std::string(), where);
      auto pol_name = optionalField(ps[i], "polarization", std::string(), where);
      if (!pattern_name) return std::move(pattern_name).error();
      if (!pol_name) return std::move(pol_name).error();
      const std::string pname = pattern_name.value();
      const std::string polname = pol_name.value();
      if (!parsePattern(pname, led_count))
        return paramError("protocol", "unknown_pattern",
                          "unknown pattern '" + pname + "' in take.json protocol.shots[" + std::to_string(i) + "]");
      expected.push_back({static_cast<int>(i), {pname, polname}});
    }
  } else {
    for (const Taken& t : taken) expected.push_back({t.index, {t.pattern.name(), toString(t.pol)}});
  }
  if (expected.empty()) return badManifest("no shots");

  for (const CameraInfo& cam : in.cameras) {
    std::vector<FrameRef>& refs = in.frames[cam.id];
    for (const auto& [index, names] : expected) {
      const Taken* found = nullptr;
      for (const Taken& t : taken)
        if (t.index == index) found = &t;  // the last non-superseded entry wins
      const std::string label = shotLabel(index, names.first, names.second);
      if (!found) return paramError("shots", "missing_shot", label + " is missing from take.json");
      std::string file;
      for (const json& f : found->frames) {
        if (!f.is_object() || f.value("camera", json()) != cam.id) continue;
        auto name = optionalField(f, "file", std::string(), label + " frame of " + cam.id);
        if (!name) return paramError("shots", "bad_manifest", name.error().message);
        file = name.value();
      }
      if (file.empty()) return paramError("shots", "missing_shot", label + " is missing for camera " + cam.id);
      refs.push_back({index, found->pattern, found->pol, file});
    }
    // In the order taken (the manifest's order), as the contact sheet shows them.
    std::vector<FrameRef> ordered;
    for (const Taken& t : taken)
      for (const FrameRef& r : refs)
        if (r.index == t.index && std::none_of(ordered.begin(), ordered.end(), [&](const FrameRef& o) {
              return o.index == r.index;
            }))
          ordered.push_back(r);
    refs = std::move(ordered);
    for (const FrameRef& r : refs)
      if (!fs::exists(dir / r.file, ec))
        return makeError(ErrorCode::NotFound, "missing_frame", r.file + ": no such file");
  }
  return in;
}

Result<cv::Mat> loadFrame(const fs::path& dir, const std::string& file) {
  cv::Mat m;
  bool handled = false;
  auto pgm = detail::readPgm(dir / file, file, handled);
  if (!pgm) return std::move(pgm).error();
  if (handled) return std::move(pgm).value();
  try {
    m = cv::imread((dir / file).string(), cv::IMREAD_UNCHANGED);
  } catch (const cv::Exception& e) {
    return makeError(ErrorCode::Storage, "bad_image", file + ": cannot read image: " + e.what());
  }
  if (m.empty()) return makeError(ErrorCode::Storage, "bad_image", file + ": cannot read image (corrupt or not an image)");
  if (m.channels() != 1)
    return makeError(ErrorCode::Storage, "bad_image", file + ": " + std::to_string(m.channels()) +
                                                          " channels, a mono frame is expected");
  if (m.depth() == CV_8U) m.convertTo(m, CV_16U);
  if (m.depth() != CV_16U) return makeError(ErrorCode::Storage, "bad_image", file + ": not an 8- or 16-bit image");
  return m;
}

// PNG into the camera's temporary directory (renamed into place whole, so
// the file needs no temporary name of its own), flushed to disk.
Status writePng(const fs::path& path, const cv::Mat& m) {
  std::vector<uchar> buf;
  try {
    if (!cv::imencode(".png", m, buf))
      return makeError(ErrorCode::Storage, "encode_failed", path.filename().string() + ": cannot encode");
  } catch (const cv::Exception& e) {
    return makeError(ErrorCode::Storage, "encode_failed", path.filename().string() + ": cannot encode: " + e.what());
  }
  return detail::writeSynced(path, std::string_view(reinterpret_cast<const char*>(buf.data()), buf.size()));
}

cv::Mat downscale(const cv::Mat& m, int max_width) {
  if (m.cols <= max_width) return m;
  cv::Mat out;
  const double s = static_cast<double>(max_width) / m.cols;
  cv::resize(m, out, cv::Size(max_width, std::max(1, static_cast<int>(std::lround(m.rows * s)))), 0, 0,
             cv::INTER_AREA);
  return out;
}

cv::Mat normalPreview(const cv::Mat& n, const cv::Mat& mask, int max_width) {
  cv::Mat p;
  n.convertTo(p, CV_8UC3, 127.5, 127.5);  // (n + 1) / 2; channels z, y, x = B, G, R
  p.setTo(cv::Scalar::all(0), mask == 0);
  return downscale(p, max_width);
}

// Linear, scaled so the 99th percentile of valid pixels is white.
cv::Mat albedoPreview(const cv::Mat& a, const cv::Mat& mask, int max_width) {
  std::vector<float> v;
  for (int y = 0; y < a.rows; y += 4) {
    const float* r = a.ptr<float>(y);
    const std::uint8_t* mr = mask.ptr<std::uint8_t>(y);
    for (int x = 0; x < a.cols; x += 4)
      if (mr[x]) v.push_back(r[x]);
  }
  double top = 1;
  if (!v.empty()) {
    auto it = v.begin() + static_cast<std::ptrdiff_t>(v.size() * 99 / 100);
    std::nth_element(v.begin(), it, v.end());
    top = std::max(1e-6, static_cast<double>(*it));
  }
  cv::Mat p;
  a.convertTo(p, CV_8UC1, 255.0 / top);
  return downscale(p, max_width);
}

// The take's shots in the order taken, 8 to a row, each labelled.
cv::Mat contactSheet(const std::vector<ShotFrame>& shots, const CameraInfo& cam) {
  const int tw = 192;
  const int th = std::max(1, static_cast<int>(std::lround(static_cast<double>(cam.height) * tw / cam.width)));
  const int label = 18, cols = 8;
  const int rows = static_cast<int>((shots.size() + cols - 1) / cols);
  const double gain = 255.0 / std::max(1.0, ((1 << cam.bit_depth) - 1 - cam.black_level) * 0.8);
  cv::Mat sheet(rows * (th + label), cols * tw, CV_8UC1, cv::Scalar(32));
  for (std::size_t i = 0; i < shots.size(); ++i) {
    cv::Mat small, f;
    cv::resize(shots[i].image, small, cv::Size(tw, th), 0, 0, cv::INTER_AREA);
    small.convertTo(f, CV_8UC1, gain, -gain * cam.black_level);
    const int cx = static_cast<int>(i % cols) * tw, cy = static_cast<int>(i / cols) * (th + label);
    f.copyTo(sheet(cv::Rect(cx, cy, tw, th)));
    char text[64];
    std::snprintf(text, sizeof text, "%02d %s %s", shots[i].index, shots[i].pattern.name().c_str(),
                  toString(shots[i].polarization).c_str());
    cv::putText(sheet, text, cv::Point(cx + 4, cy + th + 13), cv::FONT_HERSHEY_SIMPLEX, 0.4, cv::Scalar(230), 1,
                cv::LINE_AA);
  }
  return sheet;
}

// mkdtemp under recon/: recon/.cam0.tmp-XXXXXX.
Result<fs::path> makeTempDir(const fs::path& recon, const std::string& camera) {
  std::string tmpl = (recon / ("." + camera + ".tmp-XXXXXX")).string();
  if (!::mkdtemp(tmpl.data()))
    return makeError(ErrorCode::Storage, "io_error", "cannot create " + tmpl + ": " + std::strerror(errno));
  // mkdtemp makes it 0700; the outputs are as readable as the take (the
  // process's storage policy, common/files.h).
  (void)applyFileModes(tmpl, true);
  return fs::path(tmpl);
}

// Writes one camera's files into `dir` (a fresh temporary directory) on
// `threads` threads of its own, each file flushed to disk as it is written,
// while the camera is still being computed: jobs are added as their maps
// become final (the albedos, the mask and the exponent map while the normals
// are filtered; the contact sheet as soon as the frames are decoded), so the
// disk's writeback overlaps the compute. finish() waits for every job.
class CameraWriter {
 public:
  CameraWriter(fs::path dir, int threads) : dir_(std::move(dir)) {
    for (int t = 0; t < std::max(1, threads); ++t) pool_.emplace_back([this] { work(); });
  }
  // Without finish() (an error or a cancel): the jobs not yet started are dropped.
  ~CameraWriter() { close(true); }
  CameraWriter(const CameraWriter&) = delete;
  CameraWriter& operator=(const CameraWriter&) = delete;

  void add(std::string key, std::string name, std::function<Status(const fs::path&)> write) {
    {
      std::lock_guard lock(mu_);
      files_[key] = name;
      jobs_.push_back({std::move(name), std::move(write)});
    }
    cv_.notify_one();
  }
  // Every job written (or the first error); the file names by key.
  Result<json> finish() {
    close();
    if (error_) return *error_;
    return files_;
  }

 private:
  struct Job {
    std::string name;
    std::function<Status(const fs::path&)> write;
  };
  void close(bool drop_pending = false) {
    {
      std::lock_guard lock(mu_);
      closed_ = true;
      if (drop_pending) jobs_.clear();
    }
    cv_.notify_all();
    for (auto& t : pool_)
      if (t.joinable()) t.join();
  }
  void work() {
    for (;;) {
      Job job;
      {
        std::unique_lock lock(mu_);
        // The producer always closes the queue (destructor); the timeout
        // only bounds each wait.
        while (jobs_.empty() && !closed_) cv_.wait_for(lock, std::chrono::seconds(1));
        if (jobs_.empty()) return;
        job = std::move(jobs_.front());
        jobs_.pop_front();
      }
      std::optional<Error> err;
      try {
        Status st = job.write(dir_ / job.name);
        if (!st) err = std::move(st).error();
      } catch (const cv::Exception& e) {
        err = makeError(ErrorCode::Internal, "encode_failed", job.name + ": " + e.what());
      }
      if (err) {
        std::lock_guard lock(mu_);
        if (!error_) error_ = std::move(err);
      }
    }
  }

  fs::path dir_;
  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<Job> jobs_;
  bool closed_ = false;
  json files_ = json::object();
  std::optional<Error> error_;
  std::vector<std::thread> pool_;
};

// The files of the maps `stage` made final, added to `writer`.
void addStageFiles(CameraWriter& writer, detail::MapsReady stage, const CameraMaps& maps, const ReconOptions& opt,
                   int compression) {
  using detail::MapsReady;
  std::vector<std::pair<const char*, const cv::Mat*>> exrs;
  switch (stage) {
    case MapsReady::Albedos:
      exrs = {{"albedo_diffuse", &maps.albedo_diffuse}, {"albedo_specular", &maps.albedo_specular}};
      writer.add("mask", "mask.png", [&maps](const fs::path& p) { return writePng(p, maps.mask); });
      break;
    case MapsReady::SpecularExponent: exrs = {{"specular_exponent", &maps.specular_exponent}}; break;
    case MapsReady::DiffuseNormals: exrs = {{"normal_diffuse", &maps.normal_diffuse}}; break;
    case MapsReady::SpecularNormals: exrs = {{"normal_specular", &maps.normal_specular}}; break;
  }
  const int mw = std::max(16, opt.preview_max_width);
  for (const auto& [key, mat] : exrs) {
    if (mat->empty()) continue;
    const cv::Mat* m = mat;
    writer.add(key, std::string(key) + ".exr",
               [m, compression](const fs::path& p) { return detail::writeExrFloat(p, *m, compression); });
    if (opt.previews)
      writer.add(std::string(key) + "_preview", std::string(key) + ".png", [m, &maps, mw](const fs::path& p) {
        return writePng(p, m->channels() == 3 ? normalPreview(*m, maps.mask, mw) : albedoPreview(*m, maps.mask, mw));
      });
  }
}

// Removes the temporary directories unless released (error paths).
class TempDirs {
 public:
  ~TempDirs() {
    std::error_code ec;
    for (const auto& d : dirs_) fs::remove_all(d, ec);
    if (created_recon_ && fs::is_empty(recon_, ec)) fs::remove(recon_, ec);
  }
  void add(const fs::path& d) { dirs_.push_back(d); }
  void release() {
    dirs_.clear();
    created_recon_ = false;
  }
  void reconCreated(const fs::path& r) {
    recon_ = r;
    created_recon_ = true;
  }

 private:
  std::vector<fs::path> dirs_;
  fs::path recon_;
  bool created_recon_ = false;
};

}  // namespace

Result<ReconOutcome> reconstructTake(const fs::path& take_dir_in, const ReconOptions& opt) {
  const double t0 = nowMs();
  std::error_code ec;
  const fs::path take_dir = fs::absolute(take_dir_in, ec);
  auto inputs = readTake(take_dir, opt);
  if (!inputs) return std::move(inputs).error();
  TakeInputs& in = inputs.value();

  const fs::path recon = take_dir / "recon";
  TempDirs temps;
  if (!fs::exists(recon, ec)) {
    if (Status st = makeDirectories(recon); !st) return std::move(st).error();
    temps.reconCreated(recon);
  }
  struct Staged {
    std::string camera;
    fs::path tmp;
    json files;
  };
  std::vector<Staged> staged;
  ReconOutcome outcome;
  outcome.metrics = {{"cameras", json::object()}, {"retake_advised", false}, {"reasons", json::array()},
                     {"motion_score", nullptr}};
  const int threads = std::max(1, opt.threads);
  auto comp = detail::exrCompressionId(opt.exr_compression);
  if (!comp) return std::move(comp).error();
  const int compression = comp.value();
  CameraMaps maps_buf;
  auto cancelled = [&]() -> std::optional<Error> {
    if (opt.cancel && opt.cancel->load())
      return makeError(ErrorCode::NotAllowed, "cancelled", take_dir.string() + ": reconstruction cancelled");
    return std::nullopt;
  };

  for (const CameraInfo& cam : in.cameras) {
    if (auto e = cancelled()) return std::move(*e);
    const double c0 = nowMs();
    const auto& refs = in.frames.at(cam.id);
    std::vector<ShotFrame> shots(refs.size());
    std::vector<std::optional<Error>> errors(refs.size());
    std::atomic<std::size_t> next{0};
    auto work = [&] {
      for (std::size_t i; (i = next.fetch_add(1)) < refs.size();) {
        auto m = loadFrame(take_dir, refs[i].file);
        if (!m) {
          errors[i] = std::move(m).error();
          continue;
        }
        shots[i] = {refs[i].index, refs[i].pattern, refs[i].polarization, std::move(m.value()), refs[i].file};
      }
    };
    std::vector<std::thread> pool;
    for (int t = 1; t < threads; ++t) pool.emplace_back(work);
    work();
    for (auto& t : pool) t.join();
    for (auto& e : errors)
      if (e) return std::move(*e);
    const double c1 = nowMs();
    double compute_ms = 0;

    // One CameraMaps for every camera: same-sized cameras reuse its buffers
    // (the writer of the one before has finished with them).
    if (auto e = cancelled()) return std::move(*e);
    auto tmp = makeTempDir(recon, cam.id);
    if (!tmp) return std::move(tmp).error();
    temps.add(tmp.value());
    std::optional<Result<json>> written;
    {
      CameraWriter writer(tmp.value(), threads);
      if (opt.previews)
        writer.add("contact_sheet", "contact_sheet.png",
                   [&shots, &cam](const fs::path& p) { return writePng(p, contactSheet(shots, cam)); });
      using detail::MapsReady;
      auto addFiles = [&](MapsReady stage) { addStageFiles(writer, stage, maps_buf, opt, compression); };
      Status st = detail::reconstructCameraStaged(cam, shots, in.leds, opt, maps_buf,
                                                  opt.overlap_writes ? std::function<void(MapsReady)>(addFiles)
                                                                     : std::function<void(MapsReady)>());
      if (!st) return std::move(st).error();  // the writer's destructor drops the jobs not started
      compute_ms = nowMs() - c1;
      if (auto e = cancelled()) return std::move(*e);  // likewise: a cancel waits only for the files being written
      if (!opt.overlap_writes)
        for (MapsReady stage : {MapsReady::Albedos, MapsReady::SpecularExponent, MapsReady::DiffuseNormals,
                                MapsReady::SpecularNormals})
          addFiles(stage);
      written = writer.finish();
    }
    if (!*written) return std::move(*written).error();
    if (auto e = cancelled()) return std::move(*e);
    const CameraMaps* maps = &maps_buf;
    const double c2 = c1 + compute_ms;
    json info = maps->info;
    json inputs_json = json::array();
    for (const ShotFrame& s : shots)
      inputs_json.push_back({{"index", s.index}, {"pattern", s.pattern.name()},
                             {"polarization", toString(s.polarization)}, {"file", s.file}});
    json header = {{"format", "polarig.recon/1"},
                   {"take_id", textOr(in.manifest, "take_id")},
                   {"take_dir", take_dir.string()},
                   {"camera", cam.id},
                   {"width", cam.width},
                   {"height", cam.height},
                   {"protocol", in.manifest.contains("protocol") ? textOr(in.manifest.at("protocol"), "name") : ""},
                   {"inputs", inputs_json}};
    header.update(info);
    info = std::move(header);
    info["timing"]["load_ms"] = c1 - c0;
    info["timing"]["write_after_compute_ms"] = nowMs() - c2;
    json files = std::move(written->value());
    files["recon"] = "recon.json";
    info["outputs"] = files;
    info["parameters"]["exr_compression"] = opt.exr_compression;
    if (Status st = detail::writeSynced(tmp.value() / "recon.json", info.dump(2) + "\n"); !st)
      return std::move(st).error();
    if (Status st = syncDirectory(tmp.value()); !st) return std::move(st).error();
    staged.push_back({cam.id, tmp.value(), files});

    const json m = maps->info["metrics"];
    outcome.metrics["cameras"][cam.id] = m;
    // "write": what the files took after the compute (they are written
    // during it too).
    outcome.metrics["cameras"][cam.id]["timing_ms"] = {{"load", c1 - c0}, {"compute", c2 - c1}, {"write", nowMs() - c2}};
    if (m.value("retake_advised", false)) {
      outcome.metrics["retake_advised"] = true;
      for (const auto& r : m.at("reasons")) outcome.metrics["reasons"].push_back(cam.id + ": " + r.get<std::string>());
    }
    if (m.contains("motion") && m["motion"]["score"].is_number()) {
      const double s = m["motion"]["score"].get<double>();
      if (outcome.metrics["motion_score"].is_null() || s > outcome.metrics["motion_score"].get<double>())
        outcome.metrics["motion_score"] = s;
    }
  }

  // Every camera succeeded: rename them into place.
  if (auto e = cancelled()) return std::move(*e);
  for (const Staged& s : staged) {
    const fs::path target = recon / s.camera;
    if (Status st = replaceDirectory(s.tmp, target); !st) return std::move(st).error();
    json out = {{"dir", target.string()}};
    for (const auto& [key, name] : s.files.items()) out[key] = (target / name.get<std::string>()).string();
    outcome.outputs[s.camera] = out;
  }
  temps.release();
  if (Status st = syncDirectory(recon); !st) return std::move(st).error();
  outcome.seconds = (nowMs() - t0) / 1000.0;
  return outcome;
}

}  // namespace polarig::reconstruction
