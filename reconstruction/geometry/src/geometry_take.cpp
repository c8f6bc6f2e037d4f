// reconstructGeometry: take.json and recon/<camera>/ maps in,
// recon/geometry/<reference>/ out, all or nothing.
#include <stdio.h>  // renameat2
#include <fcntl.h>
#include <stdlib.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <set>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "polarig/common/files.h"
#include "polarig/geometry/geometry.h"

namespace polarig::geometry {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

double msSince(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t).count();
}

// OpenCV 4.6 reads and writes EXR only with this set, read once on first use.
void enableOpenExr() {
  static const bool once = [] {
    setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0);
    return true;
  }();
  (void)once;
}

struct TakeCameras {
  json manifest;
  std::vector<CameraModel> calibrated;  // in take.json order
  json calibration;                     // take.json "calibration" or null
  std::vector<std::string> uncalibrated;
};

Result<TakeCameras> readCameras(const fs::path& take_dir, bool require_calibration) {
  const fs::path mpath = take_dir / "take.json";
  std::error_code ec;
  if (!fs::exists(mpath, ec))
    return makeError(ErrorCode::NotFound, "not_found", mpath.string() + ": no such file (not a take directory)");
  auto text = readFile(mpath);
  if (!text) return std::move(text).error();
  TakeCameras tc;
  tc.manifest = json::parse(text.value(), nullptr, false);
  if (tc.manifest.is_discarded() || !tc.manifest.is_object())
    return paramError("take.json", "bad_manifest", "take.json: not a JSON object");
  tc.calibration = tc.manifest.value("calibration", json());
  if (require_calibration && !tc.calibration.is_object()) return tc;  // no geometry: nothing more to read
  const json cams = tc.manifest.value("cameras", json::array());
  if (!cams.is_array()) return paramError("take.json", "bad_manifest", "take.json: cameras must be an array");
  for (std::size_t i = 0; i < cams.size(); ++i) {
    auto c = cameraFromJson(cams[i], "take.json cameras[" + std::to_string(i) + "]");
    if (!c) return std::move(c).error();
    // Calibrated: the take names its calibration file (SESSION_FORMAT.md 1.1:
    // numbers typed into a rig config are not a calibration), unless the
    // caller takes take.json's cameras as they are.
    if (tc.calibration.is_object() || !require_calibration)
      tc.calibrated.push_back(std::move(c).value());
    else
      tc.uncalibrated.push_back(c.value().id);
  }
  return tc;
}

Result<cv::Mat> readMap(const fs::path& file, int type, const std::string& what) {
  enableOpenExr();
  std::error_code ec;
  if (!fs::exists(file, ec))
    return makeError(ErrorCode::NotFound, "missing_maps", file.string() + ": no such file (" + what + ")");
  cv::Mat m;
  try {
    m = cv::imread(file.string(), cv::IMREAD_UNCHANGED);
  } catch (const cv::Exception& e) {
    return makeError(ErrorCode::Storage, "bad_image", file.string() + ": cannot read: " + e.what());
  }
  if (m.empty()) return makeError(ErrorCode::Storage, "bad_image", file.string() + ": cannot read (corrupt?)");
  if (m.type() != type) return makeError(ErrorCode::Storage, "bad_image", file.string() + ": unexpected image type");
  return m;
}

Status writeImage(const fs::path& path, const cv::Mat& m, const std::vector<int>& flags = {}) {
  std::vector<uchar> buf;
  try {
    if (!cv::imencode(path.extension().string(), m, buf, flags))
      return makeError(ErrorCode::Storage, "encode_failed", path.filename().string() + ": cannot encode");
  } catch (const cv::Exception& e) {
    return makeError(ErrorCode::Storage, "encode_failed", path.filename().string() + ": cannot encode: " + e.what());
  }
  return writeFileAtomic(path, std::string_view(reinterpret_cast<const char*>(buf.data()), buf.size()), true);
}

Result<int> exrCompression(const std::string& name) {
  static const std::pair<const char*, int> kTable[] = {{"none", cv::IMWRITE_EXR_COMPRESSION_NO},
                                                       {"rle", cv::IMWRITE_EXR_COMPRESSION_RLE},
                                                       {"zips", cv::IMWRITE_EXR_COMPRESSION_ZIPS},
                                                       {"zip", cv::IMWRITE_EXR_COMPRESSION_ZIP},
                                                       {"piz", cv::IMWRITE_EXR_COMPRESSION_PIZ}};
  for (const auto& [n, v] : kTable)
    if (name == n) return v;
  return paramError("exr_compression", "bad_value", "exr_compression \"" + name + "\" is not one of none, rle, zips, zip, piz");
}

// The refined surface shaded by a light near the camera (up and to the
// left), as the reference camera sees it.
cv::Mat shadedPreview(const CameraModel& cam, const cv::Mat& normal, int max_width) {
  const cv::Vec3d l = cv::normalize(cv::Vec3d(-0.35, -0.5, -1));  // camera frame, toward the light
  cv::Mat p(normal.size(), CV_8UC1, cv::Scalar(0));
  for (int y = 0; y < normal.rows; ++y)
    for (int x = 0; x < normal.cols; ++x) {
      const cv::Vec3f m = normal.at<cv::Vec3f>(y, x);
      if (m == cv::Vec3f(0, 0, 0)) continue;
      const cv::Vec3d n = cam.R * cv::Vec3d(m[2], m[1], m[0]);
      p.at<std::uint8_t>(y, x) = cv::saturate_cast<std::uint8_t>(255 * (0.08 + 0.92 * std::max(0.0, n.dot(l))));
    }
  if (p.cols > max_width) {
    const double s = static_cast<double>(max_width) / p.cols;
    cv::resize(p, p, cv::Size(max_width, std::max(1, static_cast<int>(std::lround(p.rows * s)))), 0, 0, cv::INTER_AREA);
  }
  return p;
}

Result<fs::path> makeTempDir(const fs::path& parent, const std::string& name) {
  std::string tmpl = (parent / ("." + name + ".tmp-XXXXXX")).string();
  if (!::mkdtemp(tmpl.data()))
    return makeError(ErrorCode::Storage, "io_error", "cannot create " + tmpl + ": " + std::strerror(errno));
  std::error_code ec;
  fs::permissions(tmpl, fs::perms::owner_all | fs::perms::group_read | fs::perms::group_exec |
                            fs::perms::others_read | fs::perms::others_exec, ec);
  return fs::path(tmpl);
}

class TempDirs {
 public:
  ~TempDirs() {
    std::error_code ec;
    for (const auto& d : dirs_) fs::remove_all(d, ec);
    if (!created_.empty() && fs::is_empty(created_, ec)) fs::remove(created_, ec);
  }
  void add(const fs::path& d) { dirs_.push_back(d); }
  void created(const fs::path& d) { created_ = d; }
  void release() { dirs_.clear(), created_.clear(); }

 private:
  std::vector<fs::path> dirs_;
  fs::path created_;
};

// Each camera with its nearest by baseline; each unordered pair once, the
// one earlier in take.json the reference.
std::vector<std::pair<std::size_t, std::size_t>> defaultPairs(const std::vector<CameraModel>& cams) {
  std::set<std::pair<std::size_t, std::size_t>> pairs;
  for (std::size_t i = 0; i < cams.size(); ++i) {
    std::size_t best = i;
    double bd = 1e30;
    for (std::size_t j = 0; j < cams.size(); ++j) {
      if (j == i) continue;
      const double d = cv::norm(cams[i].centre() - cams[j].centre());
      if (d > 1e-4 && d < bd) bd = d, best = j;
    }
    if (best != i) pairs.insert({std::min(i, best), std::max(i, best)});
  }
  return {pairs.begin(), pairs.end()};
}

}  // namespace

Result<std::optional<std::string>> geometrySkipReason(const fs::path& take_dir, bool require_calibration) {
  auto tc = readCameras(take_dir, require_calibration);
  if (!tc) return std::move(tc).error();
  if (tc->calibrated.size() >= 2) return std::optional<std::string>();
  std::string why = tc->calibration.is_object() || !require_calibration
                        ? "take.json has " + std::to_string(tc->calibrated.size()) + " camera(s), geometry needs two"
                        : "take.json names no calibration (polarig calibrate, then the rig config's \"calibration\")";
  return std::optional<std::string>(why);
}

Result<GeometryOutcome> reconstructGeometry(const fs::path& take_dir_in, const GeometryOptions& opt) {
  const auto t0 = std::chrono::steady_clock::now();
  std::error_code ec;
  const fs::path take_dir = fs::absolute(take_dir_in, ec);
  auto tcr = readCameras(take_dir, opt.require_calibration);
  if (!tcr) return std::move(tcr).error();
  const TakeCameras& tc = tcr.value();
  const auto& cams = tc.calibrated;
  if (cams.size() < 2)
    return paramError("calibration", "no_calibration",
                      tc.calibration.is_object() || !opt.require_calibration
                          ? take_dir.string() + "/take.json: " + std::to_string(cams.size()) +
                                " camera(s), geometry needs two"
                          : take_dir.string() + "/take.json names no calibration (run polarig calibrate and name "
                                                "the file in the rig config's \"calibration\")");
  auto comp = exrCompression(opt.exr_compression);
  if (!comp) return std::move(comp).error();
  std::vector<std::pair<std::size_t, std::size_t>> pairs;
  auto find = [&](const std::string& id) -> std::optional<std::size_t> {
    for (std::size_t i = 0; i < cams.size(); ++i)
      if (cams[i].id == id) return i;
    return std::nullopt;
  };
  if (opt.pairs.empty()) {
    pairs = defaultPairs(cams);
  } else {
    for (const auto& [a, b] : opt.pairs) {
      auto ia = find(a), ib = find(b);
      if (!ia || !ib || a == b)
        return paramError("pairs", "unknown_camera", "pair " + a + "/" + b + ": not two calibrated cameras of the take");
      pairs.push_back({*ia, *ib});
    }
  }
  if (pairs.empty()) return paramError("pairs", "no_pairs", "no camera pair with a baseline");
  auto cancelled = [&]() -> std::optional<Error> {
    if (opt.cancel && opt.cancel->load())
      return makeError(ErrorCode::NotAllowed, "cancelled", take_dir.string() + ": geometry cancelled");
    return std::nullopt;
  };

  const fs::path recon = take_dir / "recon";
  const fs::path out_root = recon / "geometry";
  TempDirs temps;
  if (!fs::exists(out_root, ec)) {
    if (Status st = makeDirectories(out_root); !st) return std::move(st).error();
    temps.created(out_root);
  }
  const std::vector<int> exr{cv::IMWRITE_EXR_TYPE, cv::IMWRITE_EXR_TYPE_FLOAT, cv::IMWRITE_EXR_COMPRESSION,
                             comp.value()};
  struct Staged {
    std::string camera;
    fs::path tmp;
    json files;
  };
  std::vector<Staged> staged;
  GeometryOutcome outcome;
  outcome.outputs = json::object();
  outcome.metrics = json::object();

  for (const auto& [ri, oi] : pairs) {
    if (auto e = cancelled()) return std::move(*e);
    const CameraModel& ref = cams[ri];
    const CameraModel& other = cams[oi];
    const auto l0 = std::chrono::steady_clock::now();
    auto ref_img = readMap(recon / ref.id / "albedo_diffuse.exr", CV_32FC1, "the maps of camera " + ref.id);
    if (!ref_img) return std::move(ref_img).error();
    auto other_img = readMap(recon / other.id / "albedo_diffuse.exr", CV_32FC1, "the maps of camera " + other.id);
    if (!other_img) return std::move(other_img).error();
    auto mask = readMap(recon / ref.id / "mask.png", CV_8UC1, "the maps of camera " + ref.id);
    if (!mask) return std::move(mask).error();
    std::string normal_source = "normal_specular";
    if (!fs::exists(recon / ref.id / "normal_specular.exr", ec)) normal_source = "normal_diffuse";
    auto normals = readMap(recon / ref.id / (normal_source + ".exr"), CV_32FC3, "the maps of camera " + ref.id);
    if (!normals) return std::move(normals).error();
    const double t_load = msSince(l0);

    StereoOptions so = opt.stereo;
    so.threads = opt.threads;
    if (const char* dbg = std::getenv("POLARIG_STEREO_DEBUG_DIR"); dbg && *dbg && so.debug_dir.empty())
      so.debug_dir = dbg;
    RefineOptions ro = opt.refine;
    ro.threads = opt.threads;
    auto stereo = stereoDepth(ref, other, ref_img.value(), other_img.value(), mask.value(), so, normals.value());
    if (!stereo) return std::move(stereo).error();
    if (auto e = cancelled()) return std::move(*e);
    auto refined = refineDepth(ref, stereo->depth, normals.value(), ro);
    if (!refined) return std::move(refined).error();
    if (auto e = cancelled()) return std::move(*e);

    const auto w0 = std::chrono::steady_clock::now();
    auto tmp = makeTempDir(out_root, ref.id);
    if (!tmp) return std::move(tmp).error();
    temps.add(tmp.value());
    const fs::path dir = tmp.value();
    const cv::Mat position = positionsFromDepth(ref, refined->depth);
    cv::Mat depth = refined->depth.clone();
    depth.setTo(0, refined->mask == 0);
    cv::Mat position_masked = position.clone();
    position_masked.setTo(cv::Scalar::all(0), refined->mask == 0);
    for (const auto& [name, m] : {std::pair<const char*, const cv::Mat*>{"depth_stereo.exr", &stereo->depth},
                                  {"depth.exr", &depth},
                                  {"position.exr", &position_masked},
                                  {"normal.exr", &refined->normal}})
      if (Status st = writeImage(dir / name, *m, exr); !st) return std::move(st).error();
    if (Status st = writeImage(dir / "mask.png", refined->mask); !st) return std::move(st).error();
    const double jump = 20 * refined->info.value("footprint_mm", 0.3) * 1e-3;
    auto mesh = writeMeshPly(dir / "mesh.ply", ref, depth, refined->normal, ref_img.value(), jump);
    if (!mesh) return std::move(mesh).error();
    json files = {{"position", "position.exr"}, {"depth_stereo", "depth_stereo.exr"}, {"depth", "depth.exr"},
                  {"normal", "normal.exr"},     {"mask", "mask.png"},                 {"mesh", "mesh.ply"}};
    if (opt.previews) {
      if (Status st = writeImage(dir / "preview.png", shadedPreview(ref, refined->normal, 1024)); !st)
        return std::move(st).error();
      files["preview"] = "preview.png";
    }
    std::size_t wanted = 0, refined_px = 0;
    for (int y = 0; y < mask->rows; ++y)
      for (int x = 0; x < mask->cols; ++x) {
        wanted += mask->at<std::uint8_t>(y, x) != 0;
        refined_px += refined->mask.at<std::uint8_t>(y, x) != 0;
      }
    json metrics = {
        {"coverage", wanted ? static_cast<double>(refined_px) / static_cast<double>(wanted) : 0.0},
        {"stereo_valid_fraction", stereo->info.value("valid_fraction", 0.0)},
        {"refined_pixels", refined_px},
        {"change_from_stereo_rms_mm", refined->info.value("change_from_stereo_rms_mm", 0.0)},
        {"tangent_residual_rms_mm", refined->info.value("tangent_residual_rms_mm", json())},
        {"mesh", {{"vertices", mesh->vertices}, {"faces", mesh->faces}}}};
    json info = {{"format", "polarig.geometry/1"},
                 {"take_id", tc.manifest.value("take_id", "")},
                 {"take_dir", take_dir.string()},
                 {"camera", ref.id},
                 {"pair", {ref.id, other.id}},
                 {"calibration", tc.calibration},
                 {"inputs",
                  {{"stereo_images", {"recon/" + ref.id + "/albedo_diffuse.exr", "recon/" + other.id + "/albedo_diffuse.exr"}},
                   {"normals", "recon/" + ref.id + "/" + normal_source + ".exr"},
                   {"mask", "recon/" + ref.id + "/mask.png"}}},
                 {"parameters",
                  {{"stereo",
                    {{"depth_range_m", so.depth_range_m}, {"block_mm", so.block_mm},
                     {"block_size", stereo->info.value("block_size", so.block_size)},
                     {"region_step_px", so.region_step_px}, {"region_min_fraction", so.region_min_fraction},
                     {"max_view_angle_deg", so.max_view_angle_deg},
                     {"warp_pass_px", so.warp_pass_px}, {"warp_passes", so.warp_passes},
                     {"uniqueness_ratio", so.uniqueness_ratio}, {"lr_max_diff", so.lr_max_diff},
                     {"speckle_window", so.speckle_window}, {"subpixel_iterations", so.subpixel_iterations},
                     {"refine_window", so.refine_window}, {"outlier_px", so.outlier_px},
                     {"downscale", so.downscale}}},
                   {"refine",
                    {{"lambda", ro.lambda}, {"normal_lowpass_mm", ro.normal_lowpass_mm},
                     {"max_iterations", ro.max_iterations}, {"tolerance_um", ro.tolerance_um},
                     {"coarse_levels", ro.coarse_levels}, {"robust_mm", ro.robust_mm},
                     {"robust_rounds", ro.robust_rounds}}},
                   {"exr_compression", opt.exr_compression}}},
                 {"stereo", stereo->info},
                 {"refine", refined->info},
                 {"metrics", metrics},
                 {"outputs", files},
                 {"timing_ms",
                  {{"load", t_load},
                   {"stereo", stereo->info.value("timing_ms", json())},
                   {"refine", refined->info.value("timing_ms", json())},
                   {"write", msSince(w0)}}}};
    if (Status st = writeFileAtomic(dir / "geometry.json", info.dump(2) + "\n", true); !st) return std::move(st).error();
    if (Status st = syncDirectory(dir); !st) return std::move(st).error();
    files["geometry"] = "geometry.json";
    staged.push_back({ref.id, dir, files});
    outcome.metrics[ref.id] = metrics;
    outcome.metrics[ref.id]["pair"] = {ref.id, other.id};
    outcome.metrics[ref.id]["timing_ms"] = info["timing_ms"];
  }

  if (auto e = cancelled()) return std::move(*e);
  for (const Staged& s : staged) {
    const fs::path target = out_root / s.camera;
    if (Status st = replaceDirectory(s.tmp, target); !st) return std::move(st).error();
    json out = {{"dir", target.string()}};
    for (const auto& [key, name] : s.files.items()) out[key] = (target / name.get<std::string>()).string();
    outcome.outputs[s.camera] = out;
  }
  temps.release();
  if (Status st = syncDirectory(out_root); !st) return std::move(st).error();
  outcome.seconds = msSince(t0) / 1000.0;
  return outcome;
}

json geometryForTake(const fs::path& take_dir, const GeometryOptions& options) {
  auto skip = geometrySkipReason(take_dir, options.require_calibration);
  if (!skip) return {{"error", skip.error().message}, {"reason", skip.error().reason}};
  if (skip.value()) return {{"skipped", *skip.value()}};
  auto gr = reconstructGeometry(take_dir, options);
  if (!gr) return {{"error", gr.error().message}, {"reason", gr.error().reason}};
  return {{"outputs", gr->outputs}, {"metrics", gr->metrics}, {"seconds", gr->seconds}};
}

}  // namespace polarig::geometry
