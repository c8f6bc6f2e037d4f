// The reconstruction core: diffuse/specular separation, albedo and normal maps
// from a take's frames (SESSION_FORMAT.md "Reconstruction outputs"; formulas in
// TECHNIQUE.md, choices in docs/reconstruction.md). Depends on no driver and no
// daemon code: the daemon calls reconstructTake() from a worker after a take,
// `polarig reconstruct` calls it offline, tests and the bench call
// reconstructCamera() on frames held in memory.
//
// Thread-safety: reentrant. Every call owns its data; one call uses
// ReconOptions::threads threads of its own. Two concurrent calls on the same
// take directory race on recon/<camera> (the last rename wins, each output
// directory stays whole); the daemon should queue one call per take.
#pragma once

#include <array>
#include <atomic>
#include <filesystem>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "polarig/common/pattern.h"
#include "polarig/common/result.h"

namespace polarig::reconstruction {

struct ReconOptions {
  std::optional<std::string> camera;     // only this camera (default: every camera of the take)
  double motion_retake_threshold = 0.02; // overall motion score above this: retake advised
  int threads = 2;                       // per-pixel work and image decoding
  double noise_k = 4.0;                  // "beyond noise" = more than noise_k sigma
  double min_signal = 0.02;              // no signal: full-on cross below this fraction of full scale
  double read_noise_dn = 2.0;            // used when the take has no dark shot to measure it from
  double electrons_per_dn = 4.0;         // photon noise: variance = value / electrons_per_dn (DN^2)
  bool previews = true;                  // PNG previews and the contact sheet
  int preview_max_width = 1024;          // previews are downscaled to at most this width
  double smooth_sigma_px = 0;            // >0: Gaussian pre-filter of every shot (trades detail for noise)
  // The Gaussian filter of the normal vectors before normalisation (albedo
  // maps stay unfiltered). Unset (the default): its width is chosen per take
  // and per map from the data and the noise model (Stein's unbiased risk
  // estimate over widths 0-4 px); set: that width, 0 turns the filter off.
  // docs/reconstruction.md "Denoising".
  std::optional<double> diffuse_normal_sigma_px;
  std::optional<double> specular_normal_sigma_px;
  // With a width chosen from the data: also a width per region (each
  // evaluated tile's own risk curve, shrunk half-way toward the take's width),
  // the map filtered at the tiles' narrowest and widest width and blended per
  // pixel by a smooth weight map. Off by default: on the skin takes it is
  // better on 29 of 32 maps, but not on two relief takes' specular
  // (docs/reconstruction.md "A width per region").
  bool per_region_filter = false;
  // The Phong exponent map from the gradient shots (specular_exponent.exr),
  // where the specular signal allows (docs/reconstruction.md).
  bool specular_exponent = true;
  // Lossless OpenEXR codec of the maps: "rle" (default: as small as "zip"
  // on float32 normals, several times faster), "none", "zips", "zip", "piz".
  // docs/session-format.md "Reconstruction outputs".
  std::string exr_compression = "rle";
  // reconstructTake writes each map while the rest of the camera is computed
  // (the albedos while the normals are filtered, ...); false: every file
  // after the compute, as before 2026-12-17 (kept to measure the difference).
  bool overlap_writes = true;
  // Set by another thread to stop reconstructTake at its next step (between
  // cameras and around each camera's compute and write): it then returns
  // NotAllowed "cancelled" and leaves recon/ as it was.
  const std::atomic<bool>* cancel = nullptr;
};

// One camera as take.json describes it.
struct CameraInfo {
  std::string id;
  int width = 0;
  int height = 0;
  int bit_depth = 16;
  double black_level = 0;
  double fx = 1, fy = 1, cx = 0, cy = 0;
  std::array<double, 9> rotation{1, 0, 0, 0, 1, 0, 0, 0, 1};  // rig -> camera, row-major
  std::array<double, 3> translation{0, 0, 0};                 // X_cam = R X_rig + t
  std::array<double, 5> distortion{0, 0, 0, 0, 0};            // k1 k2 p1 p2 k3 (OpenCV); view rays undistort
};

// One frame of one shot, decoded: CV_16UC1 linear sensor values.
struct ShotFrame {
  int index = 0;  // protocol index
  Pattern pattern;
  Polarization polarization = Polarization::Cross;
  cv::Mat image;
  std::string file;  // for messages and recon.json ("frames/cam0/03_xm_cross.pgm")
};

// The maps of one camera, in memory. Normals are CV_32FC3 with channels in
// file order of an OpenCV write (channel 0 = z, 1 = y, 2 = x: the EXR's R, G,
// B = x, y, z), unit vectors in the rig frame, (0, 0, 0) where invalid.
// Albedos are CV_32FC1: DN above dark divided by the sensor's full scale
// (2^bit_depth - 1), diffuse with the factor 2 of cross = D / 2. A map the
// protocol cannot make is an empty Mat, with the reason in info["skipped"].
struct CameraMaps {
  cv::Mat normal_diffuse;
  cv::Mat normal_specular;
  cv::Mat albedo_diffuse;
  cv::Mat albedo_specular;
  cv::Mat mask;  // CV_8UC1, 255 valid
  // CV_32FC1 Phong exponent m, 0 where not estimated; empty without specular maps.
  cv::Mat specular_exponent;
  cv::Mat filter_scratch;  // working memory of the normal filters, kept for reuse (not an output)
  // {"methods": {...}, "skipped": {...}, "parameters": {...}, "metrics": {...},
  //  "timing": {"compute_ms"}}; metrics hold valid_fraction, saturated_fraction,
  //  specular_negative_fraction, no_signal_fraction, motion, retake_advised, reasons.
  nlohmann::json info;
};

// The per-pixel work for one camera. Errors: InvalidParams naming the shot or
// what the protocol lacks ("protocol has no full-on or complement pair under
// cross: cannot make diffuse normals"), "sizes differ: ..." naming the file.
Result<CameraMaps> reconstructCamera(const CameraInfo& camera, const std::vector<ShotFrame>& shots,
                                     const std::vector<Vec3>& leds, const ReconOptions& options);

// The same into `maps`, reusing its buffers when they have the right size
// (a long-lived worker keeps one CameraMaps per camera and saves the page
// faults of fresh output memory, which cost more than the arithmetic).
Status reconstructCameraInto(const CameraInfo& camera, const std::vector<ShotFrame>& shots,
                             const std::vector<Vec3>& leds, const ReconOptions& options, CameraMaps& maps);

struct ReconOutcome {
  // {"<camera>": {"dir": "/abs/.../recon/cam0", "normal_diffuse": "/abs/...exr", ...}}
  nlohmann::json outputs;
  // {"cameras": {"<camera>": metrics}, "retake_advised": bool, "reasons": ["cam0: ..."],
  //  "motion_score": max over cameras (null when no complement pairs)}
  nlohmann::json metrics;
  double seconds = 0;  // wall time of the whole call
};

// Reads TAKE_DIR/take.json and its frames, writes recon/<camera>/ for every
// camera (or options.camera). All or nothing: every camera is built in
// recon/.<camera>.tmp-XXXXXX/ and the directories are renamed into place only
// when all cameras succeeded (an older recon/<camera> is swapped out
// atomically); on error the temporary directories are removed and recon/ is
// left as it was. Errors carry one line naming the file or shot: NotFound for
// a missing take.json or frame file, Storage for unreadable/unwritable files
// and corrupt images, InvalidParams for bad manifests and protocols.
Result<ReconOutcome> reconstructTake(const std::filesystem::path& take_dir, const ReconOptions& options);

}  // namespace polarig::reconstruction
