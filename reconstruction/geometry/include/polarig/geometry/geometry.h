// Geometry of a take (SESSION_FORMAT.md "Geometry outputs"): stereo depth
// from a calibrated camera pair on the cross-polarized full-on image, refined
// with the normal maps (Nehab et al. 2005: a linear least squares in per-pixel
// depth, positions for the low frequencies, normals for the high ones), a
// mesh, previews and geometry.json. The steps are separate functions on data
// in memory (tests and the bench call them); reconstructGeometry() runs them
// on a take directory after reconstructTake() wrote the maps.
// Thread-safety: reentrant.
#pragma once

#include <atomic>
#include <filesystem>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "polarig/common/result.h"
#include "polarig/geometry/camera_model.h"

namespace polarig::geometry {

struct StereoOptions {
  // Depths searched, metres along the reference camera's axis around the
  // rig origin's depth (the subject's head, SESSION_FORMAT.md).
  double depth_range_m = 0.15;
  // SGBM window on the subject, millimetres: turned into pixels by the
  // pixel footprint at the rig origin's depth (odd, 3-11). 1.6 mm spans a
  // few of skin's freckle- and pore-scale features. block_size > 0 overrides.
  double block_mm = 1.6;
  int block_size = 0;            // SGBM window, pixels (odd); 0: from block_mm
  int uniqueness_ratio = 10;     // SGBM, percent
  int lr_max_diff = 1;           // left-right check, pixels (SGBM disp12MaxDiff)
  int speckle_window = 100;      // SGBM speckle filter, pixels (0: off)
  int subpixel_iterations = 3;   // gradient refinement of SGBM's disparities on a window
  int refine_window = 7;         // its window, pixels (odd)
  // A disparity further than this from the 5x5 median of its valid
  // neighbours is a mismatch and dropped (pixels; 0: off).
  double outlier_px = 1.0;
  // Regions after the refinement: valid pixels joined where neighbouring
  // disparities differ by at most region_step_px; a region smaller than
  // region_min_fraction of all valid pixels is a mismatch cluster (a
  // wrong match that is smooth in itself, which the per-pixel checks keep)
  // and dropped. 0: off.
  double region_step_px = 1.0;
  double region_min_fraction = 0.01;
  // Grazing views: with the reference's normal map, pixels whose measured
  // normal is further than this from the direction to either camera are
  // not matched (the two views foreshorten the skin too differently).
  // Degrees; 0 or 90: off.
  double max_view_angle_deg = 78;
  // Second pass against foreshortening (stereo.cpp): SGBM again on the
  // other image warped by the first pass's smoothed disparities, searching
  // +- this many pixels around them. 0: one pass.
  double warp_pass_px = 8;
  int warp_passes = 2;  // each from the last one's disparities (coverage grows from the matched)
  // Match on an image reduced by this (>= 1; 0: auto, so that at most 384
  // disparities are searched: 12 MP sensors match at about 3 MP).
  double downscale = 0;
  int threads = 2;
  // Diagnosis (POLARIG_STEREO_DEBUG_DIR for reconstructGeometry): when set,
  // the rectified images, the disparity and a map of which check dropped
  // each rectified pixel are written there as PNGs, and SGBM is run again
  // with each of its own checks off to attribute its failures (slow).
  std::string debug_dir;
};

struct StereoResult {
  cv::Mat depth;  // CV_32FC1 on the reference grid: camera z, metres; 0 invalid
  nlohmann::json info;  // rectification, disparity range, valid fractions, timing
};

// Stereo depth on `ref`'s pixel grid. Images: CV_32FC1 (the cross-polarized
// full-on images, any linear scale), same size as their cameras; `ref_mask`
// (CV_8UC1, optional) limits where depth is wanted. Errors: InvalidParams
// naming the camera (sizes differ from the calibration, a zero baseline, no
// overlap of the two views).
// `ref_normals` (optional, CV_32FC3 (z, y, x) rig-frame unit normals as the
// maps hold them) masks the grazing views (max_view_angle_deg).
Result<StereoResult> stereoDepth(const CameraModel& ref, const CameraModel& other, const cv::Mat& ref_image,
                                 const cv::Mat& other_image, const cv::Mat& ref_mask, const StereoOptions& options,
                                 const cv::Mat& ref_normals = cv::Mat());

struct RefineOptions {
  // Weight of the position term against the normal term, lambda E_p +
  // (1 - lambda) E_n (Nehab et al.'s notation; both terms in metres^2 per
  // pixel, so the split between the two bands depends on the pixel size: at
  // 0.01 positions win for wavelengths above ~2 pi / sqrt(lambda) = 63 px).
  // Chosen in docs/reconstruction.md "Geometry".
  double lambda = 0.01;
  // Normal correction (Nehab et al. section 4): the measured normals' band
  // of wavelengths above this (Gaussian sigma = L / 2 pi on the surface) is
  // replaced by the stereo surface's. Millimetres; 0: off.
  double normal_lowpass_mm = 60;
  int max_iterations = 400;  // conjugate gradient, per level
  // The CG stops when the residual means less than this RMS depth error
  // (micrometres; refine.cpp says how), per level: 1/200 of the 0.1 mm the
  // refined depth is held to.
  double tolerance_um = 0.5;
  // Coarse-to-fine warm start: up to this many levels of 2x2 blocks are
  // solved first, each coarser solution starting the next finer level's
  // CG (levels stop below 20 000 pixels). 0: the CG starts from the stereo depth.
  int coarse_levels = 4;
  // Robust position term: after a first solve, each pixel's position
  // weight becomes lambda / (1 + (r / robust_mm)^2) (Cauchy) with r its
  // distance from the solved surface, and the system is solved again from
  // the last solution, robust_rounds times: a stereo mismatch left by
  // stereo's checks then no longer pulls the surface, the normals carry it.
  // 0 rounds: plain least squares.
  double robust_mm = 1.5;
  int robust_rounds = 1;
  int threads = 2;  // the conjugate gradient's sparse products (OpenMP, when built with it)
};

struct RefineResult {
  cv::Mat depth;   // CV_32FC1, camera z, metres; 0 invalid
  cv::Mat normal;  // CV_32FC3 (z, y, x) rig frame: normals of the refined surface
  cv::Mat mask;    // CV_8UC1
  nlohmann::json info;  // iterations, residuals, timing
};

// The refinement. `stereo_depth` as stereoDepth gives it; `normals` CV_32FC3
// (z, y, x) unit rig-frame normals as the maps hold them, 0 where invalid.
// Pixels need a depth and a normal.
Result<RefineResult> refineDepth(const CameraModel& cam, const cv::Mat& stereo_depth, const cv::Mat& normals,
                                 const RefineOptions& options);

// Points of a depth map in the rig frame: CV_32FC3 (z, y, x) as the EXR
// wants them (R, G, B = x, y, z), 0 where depth is 0.
cv::Mat positionsFromDepth(const CameraModel& cam, const cv::Mat& depth);
// Normals of a depth map's surface (central differences), rig frame, (z, y, x).
cv::Mat normalsFromDepth(const CameraModel& cam, const cv::Mat& depth);

// Binary little-endian PLY of the grid: float x y z (rig frame, metres),
// float nx ny nz, uchar red green blue (albedo, CV_32FC1 linear, shown
// with sRGB gamma); triangles where a 2x2 block is valid and its depths
// differ by less than `max_jump_m`. Returns vertex and face counts.
struct MeshStats {
  std::size_t vertices = 0, faces = 0;
};
Result<MeshStats> writeMeshPly(const std::filesystem::path& file, const CameraModel& cam, const cv::Mat& depth,
                               const cv::Mat& normal, const cv::Mat& albedo, double max_jump_m);

struct GeometryOptions {
  // Reference/other camera ids; empty: each camera with its nearest by
  // baseline, each unordered pair once, the first in take.json the reference.
  std::vector<std::pair<std::string, std::string>> pairs;
  StereoOptions stereo;
  RefineOptions refine;
  // Geometry needs take.json "calibration" (cameras from a calibration
  // file); false: take.json's cameras as they are (e.g. a sim rig's exact
  // typed numbers).
  bool require_calibration = true;
  std::string exr_compression = "zip";
  bool previews = true;
  int threads = 2;
  const std::atomic<bool>* cancel = nullptr;
};

struct GeometryOutcome {
  nlohmann::json outputs;  // {"<camera>": {"dir", "mesh", ...}}
  nlohmann::json metrics;  // {"<camera>": geometry.json metrics}
  double seconds = 0;
};

// Why a take has no geometry, or nullopt when it can have some: no
// take.json `calibration` (unless !require_calibration), fewer than two
// cameras. Bad manifests are errors.
Result<std::optional<std::string>> geometrySkipReason(const std::filesystem::path& take_dir,
                                                      bool require_calibration = true);

// recon/geometry/<reference>/ for every pair, all or nothing (built in
// temporary directories, renamed into place when all pairs succeeded).
// Needs recon/<camera>/ from reconstructTake. Errors: one line naming the
// camera or file (no calibration, image sizes that differ from it, cameras
// that do not overlap, missing maps).
Result<GeometryOutcome> reconstructGeometry(const std::filesystem::path& take_dir, const GeometryOptions& options);

// The one decision whether a take gets geometry, and the geometry when it
// does, as `polarig reconstruct` and polarigd's reconstruction worker both
// run it after the maps (calibrated takes with two cameras,
// options.require_calibration). Returns what reconstruction.completed's
// and the batch summary's "geometry" carry: {"outputs", "metrics",
// "seconds"} after a run, {"skipped": why} for a take that has none,
// {"error": message, "reason"} when it failed (the maps are left as they are).
nlohmann::json geometryForTake(const std::filesystem::path& take_dir, const GeometryOptions& options);

}  // namespace polarig::geometry
