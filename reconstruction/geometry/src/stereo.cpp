// Stereo depth: rectification, SGBM with its left-right check, a gradient
// (Lucas-Kanade) refinement of the disparities on a window, triangulation
// onto the reference camera's own pixel grid.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>

#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "polarig/geometry/geometry.h"

namespace polarig::geometry {
namespace {

using nlohmann::json;

double msSince(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t).count();
}

// The value below which `fraction` of the pixels (under mask) lie.
double percentile(const cv::Mat& img, const cv::Mat& mask, double fraction) {
  std::vector<float> v;
  for (int y = 0; y < img.rows; y += 2)
    for (int x = 0; x < img.cols; x += 2)
      if (mask.empty() || mask.at<std::uint8_t>(y, x)) v.push_back(img.at<float>(y, x));
  if (v.empty()) return 1;
  auto it = v.begin() + static_cast<std::ptrdiff_t>(std::min(v.size() - 1, static_cast<std::size_t>(v.size() * fraction)));
  std::nth_element(v.begin(), it, v.end());
  return std::max(1e-12, static_cast<double>(*it));
}

cv::Matx33d rotZ(double a) { return {std::cos(a), -std::sin(a), 0, std::sin(a), std::cos(a), 0, 0, 0, 1}; }

// Gradient refinement of a disparity map (SGBM's parabola fit locks toward
// whole pixels): for every valid pixel the shift that best aligns left and
// right (offsets removed) over a window, d <- d - sum(g e) / sum(g g) with
// e = L(x) - R(x - d) and g = R'(x - d), a few times.
void refineDisparity(const cv::Mat& L, const cv::Mat& R, cv::Mat& disp, const cv::Mat& valid, int window,
                     int iterations) {
  cv::Mat gR;
  cv::Sobel(R, gR, CV_32F, 1, 0, 3, 1.0 / 8);
  const cv::Size win(window, window);
  cv::Mat boxL;
  cv::boxFilter(L, boxL, CV_32F, win);
  const cv::Mat Lz = L - boxL;
  cv::Mat mapx(L.size(), CV_32F), mapy(L.size(), CV_32F);
  for (int y = 0; y < L.rows; ++y) {
    float* my = mapy.ptr<float>(y);
    for (int x = 0; x < L.cols; ++x) my[x] = static_cast<float>(y);
  }
  cv::Mat Rw, gw, boxR, boxG, e, ge, gg;
  for (int it = 0; it < iterations; ++it) {
    for (int y = 0; y < L.rows; ++y) {
      float* mx = mapx.ptr<float>(y);
      const float* d = disp.ptr<float>(y);
      for (int x = 0; x < L.cols; ++x) mx[x] = static_cast<float>(x) - d[x];
    }
    cv::remap(R, Rw, mapx, mapy, cv::INTER_LINEAR, cv::BORDER_REPLICATE);
    cv::remap(gR, gw, mapx, mapy, cv::INTER_LINEAR, cv::BORDER_REPLICATE);
    cv::boxFilter(Rw, boxR, CV_32F, win);
    cv::boxFilter(gw, boxG, CV_32F, win);
    e = Lz - (Rw - boxR);  // L(x) - R(x - d), offsets removed
    const cv::Mat gz = gw - boxG;
    cv::boxFilter(gz.mul(e), ge, CV_32F, win, cv::Point(-1, -1), false);
    cv::boxFilter(gz.mul(gz), gg, CV_32F, win, cv::Point(-1, -1), false);
    for (int y = 0; y < L.rows; ++y) {
      float* d = disp.ptr<float>(y);
      const float* a = ge.ptr<float>(y);
      const float* b = gg.ptr<float>(y);
      const std::uint8_t* v = valid.ptr<std::uint8_t>(y);
      for (int x = 0; x < L.cols; ++x) {
        if (!v[x] || b[x] <= 1e-12f) continue;
        // L(x) = R(x - d - s) ~ Rw - g s, so e + g s = 0 in the least squares over the window.
        d[x] -= std::clamp(a[x] / b[x], -1.0f, 1.0f);
      }
    }
  }
}

// Drops the small regions of a disparity map: valid pixels are joined to
// their 4-neighbours whose disparity differs by at most `step`; a region of
// fewer than `min_pixels` is cleared from `valid`. Returns the pixels dropped.
std::size_t dropSmallRegions(const cv::Mat& disp, cv::Mat& valid, double step, std::size_t min_pixels) {
  const int W = disp.cols, H = disp.rows;
  std::vector<int> label(static_cast<std::size_t>(W) * H, -1);
  std::vector<int> stack, members;
  std::size_t dropped = 0;
  int next = 0;
  for (int y0 = 0; y0 < H; ++y0)
    for (int x0 = 0; x0 < W; ++x0) {
      const std::size_t k0 = static_cast<std::size_t>(y0) * W + x0;
      if (!valid.at<std::uint8_t>(y0, x0) || label[k0] >= 0) continue;
      members.clear();
      stack.assign(1, static_cast<int>(k0));
      label[k0] = next;
      while (!stack.empty()) {
        const int k = stack.back();
        stack.pop_back();
        members.push_back(k);
        const int x = k % W, y = k / W;
        const float d = disp.at<float>(y, x);
        const int nx[4] = {x - 1, x + 1, x, x}, ny[4] = {y, y, y - 1, y + 1};
        for (int i = 0; i < 4; ++i) {
          if (nx[i] < 0 || ny[i] < 0 || nx[i] >= W || ny[i] >= H) continue;
          const std::size_t kn = static_cast<std::size_t>(ny[i]) * W + nx[i];
          if (label[kn] >= 0 || !valid.at<std::uint8_t>(ny[i], nx[i])) continue;
          if (std::abs(disp.at<float>(ny[i], nx[i]) - d) > step) continue;
          label[kn] = next;
          stack.push_back(static_cast<int>(kn));
        }
      }
      ++next;
      if (members.size() < min_pixels) {
        for (int k : members) valid.at<std::uint8_t>(k / W, k % W) = 0;
        dropped += members.size();
      }
    }
  return dropped;
}

// A dense, smooth guess of a disparity field from its valid pixels:
// normalised convolution at sigma, then 4x wider scales for what is still
// a hole (a wide Gaussian runs on a reduced image). Only where `where`.
cv::Mat fillSmooth(const cv::Mat& disp, const cv::Mat& valid, const cv::Mat& where, double sigma, cv::Mat& scale) {
  cv::Mat w, dw;
  valid.convertTo(w, CV_32F, 1.0 / 255);
  dw = disp.mul(w);
  cv::Mat out(disp.size(), CV_32FC1, cv::Scalar(0)), have(disp.size(), CV_8UC1, cv::Scalar(0));
  scale = cv::Mat(disp.size(), CV_32FC1, cv::Scalar(0));  // the sigma each pixel's guess came from
  for (double s = sigma; s < 4 * std::max(disp.cols, disp.rows); s *= 4) {
    const int reduce = std::max(1, static_cast<int>(s / 3));
    cv::Mat bw, bdw;
    if (reduce > 1) {
      const cv::Size small((disp.cols + reduce - 1) / reduce, (disp.rows + reduce - 1) / reduce);
      cv::resize(w, bw, small, 0, 0, cv::INTER_AREA);
      cv::resize(dw, bdw, small, 0, 0, cv::INTER_AREA);
      cv::GaussianBlur(bw, bw, cv::Size(0, 0), s / reduce, s / reduce, cv::BORDER_CONSTANT);
      cv::GaussianBlur(bdw, bdw, cv::Size(0, 0), s / reduce, s / reduce, cv::BORDER_CONSTANT);
      cv::resize(bw, bw, disp.size(), 0, 0, cv::INTER_LINEAR);
      cv::resize(bdw, bdw, disp.size(), 0, 0, cv::INTER_LINEAR);
    } else {
      cv::GaussianBlur(w, bw, cv::Size(0, 0), s, s, cv::BORDER_CONSTANT);
      cv::GaussianBlur(dw, bdw, cv::Size(0, 0), s, s, cv::BORDER_CONSTANT);
    }
    bool holes = false;
    for (int y = 0; y < disp.rows; ++y)
      for (int x = 0; x < disp.cols; ++x) {
        if (!where.at<std::uint8_t>(y, x) || have.at<std::uint8_t>(y, x)) continue;
        const float ww = bw.at<float>(y, x);
        if (ww > 1e-3f) {
          out.at<float>(y, x) = bdw.at<float>(y, x) / ww;
          have.at<std::uint8_t>(y, x) = 1;
          scale.at<float>(y, x) = static_cast<float>(s);
        } else {
          holes = true;
        }
      }
    if (!holes) break;
  }
  return out;
}

// Diagnosis (StereoOptions::debug_dir): rectified images, disparity, and
// the check that dropped each rectified pixel, attributed by re-running
// SGBM with one of its own checks off at a time. Colours (BGR): black
// unlit, red uniqueness, orange left-right check, blue speckle filter,
// white several or none of those (the search range, the blind band),
// yellow the 5x5 median check, magenta the region filter, grey valid.
template <typename Rerun>
void writeStereoDebug(const std::string& dir, const std::string& id, const cv::Mat& L8, const cv::Mat& R8,
                      const cv::Mat& disp, const cv::Mat& lit, const cv::Mat& sgbm_valid, const cv::Mat& median_kept,
                      const cv::Mat& valid, Rerun rerun, const StereoOptions& opt, json& info) {
  const std::filesystem::path d(dir);
  std::error_code ec;
  std::filesystem::create_directories(d, ec);
  cv::imwrite((d / ("rect_left_" + id + ".png")).string(), L8);
  cv::imwrite((d / ("rect_right_" + id + ".png")).string(), R8);
  double lo = 0, hi = 1;
  cv::minMaxLoc(disp, &lo, &hi, nullptr, nullptr, valid);
  cv::Mat d8;
  disp.convertTo(d8, CV_8U, 250 / std::max(1e-6, hi - lo), -lo * 250 / std::max(1e-6, hi - lo));
  d8.setTo(0, valid == 0);
  cv::imwrite((d / ("disparity_" + id + ".png")).string(), d8);
  const cv::Mat no_uniq = rerun(0, opt.lr_max_diff, opt.speckle_window);
  const cv::Mat no_lr = rerun(opt.uniqueness_ratio, -1, opt.speckle_window);
  const cv::Mat no_speckle = rerun(opt.uniqueness_ratio, opt.lr_max_diff, 0);
  cv::Mat why(L8.size(), CV_8UC3, cv::Scalar(0, 0, 0));
  std::size_t n_uniq = 0, n_lr = 0, n_speckle = 0, n_other = 0, n_median = 0, n_region = 0, n_lit = 0;
  for (int y = 0; y < why.rows; ++y)
    for (int x = 0; x < why.cols; ++x) {
      if (!lit.at<std::uint8_t>(y, x)) continue;
      ++n_lit;
      cv::Vec3b& c = why.at<cv::Vec3b>(y, x);
      if (!sgbm_valid.at<std::uint8_t>(y, x)) {
        const bool u = no_uniq.at<std::uint8_t>(y, x), l = no_lr.at<std::uint8_t>(y, x),
                   s = no_speckle.at<std::uint8_t>(y, x);
        if (u + l + s != 1) c = {255, 255, 255}, ++n_other;
        else if (u) c = {0, 0, 255}, ++n_uniq;
        else if (l) c = {0, 140, 255}, ++n_lr;
        else c = {255, 0, 0}, ++n_speckle;
      } else if (!median_kept.at<std::uint8_t>(y, x)) {
        c = {0, 255, 255}, ++n_median;
      } else if (!valid.at<std::uint8_t>(y, x)) {
        c = {255, 0, 255}, ++n_region;
      } else {
        c = {160, 160, 160};
      }
    }
  cv::imwrite((d / ("why_" + id + ".png")).string(), why);
  info["debug_dropped_px"] = {{"lit", n_lit},          {"uniqueness", n_uniq}, {"left_right", n_lr},
                              {"speckle", n_speckle},  {"sgbm_other", n_other}, {"median_check", n_median},
                              {"region_filter", n_region}};
}

}  // namespace

Result<StereoResult> stereoDepth(const CameraModel& ref, const CameraModel& other, const cv::Mat& ref_image,
                                 const cv::Mat& other_image, const cv::Mat& ref_mask, const StereoOptions& opt,
                                 const cv::Mat& ref_normals) {
  const auto t0 = std::chrono::steady_clock::now();
  for (const auto& [cam, img] : {std::pair{&ref, &ref_image}, {&other, &other_image}}) {
    if (img->cols != cam->width || img->rows != cam->height)
      return paramError("calibration", "size_mismatch",
                        "camera " + cam->id + ": image is " + std::to_string(img->cols) + "x" +
                            std::to_string(img->rows) + ", its calibration is for " + std::to_string(cam->width) +
                            "x" + std::to_string(cam->height));
    if (img->type() != CV_32FC1)
      return paramError("images", "bad_image", "camera " + cam->id + ": stereo wants a CV_32FC1 image");
  }
  if (!ref_normals.empty() && (ref_normals.size() != ref_image.size() || ref_normals.type() != CV_32FC3))
    return paramError("normals", "size_mismatch", "camera " + ref.id + ": the normal map differs from the image in size or type");
  StereoResult out;
  json& info = out.info;
  info["pair"] = {ref.id, other.id};

  // Relative pose, reference camera frame to the other's: X_o = Rrel X_r + trel.
  const cv::Matx33d Rrel = other.R * ref.R.t();
  const cv::Vec3d trel = other.t - Rrel * ref.t;
  const double baseline = cv::norm(trel);
  if (baseline < 1e-4)
    return paramError("pairs", "no_baseline", "cameras " + ref.id + " and " + other.id + " share a centre: no stereo");
  cv::Mat R1m, R2m, P1m, P2m, Qm;
  cv::stereoRectify(cv::Mat(ref.K()), ref.distCoeffs(), cv::Mat(other.K()), other.distCoeffs(),
                    cv::Size(ref.width, ref.height), cv::Mat(Rrel), cv::Mat(trel), R1m, R2m, P1m, P2m, Qm,
                    cv::CALIB_ZERO_DISPARITY, -1);
  // Turn the rectified frame about its axis so the other camera sits on +x
  // (the reference is SGBM's left image whatever the rig's layout).
  cv::Matx33d R1(R1m), R2(R2m);
  const cv::Vec3d other_centre = R1 * (-(Rrel.t() * trel));
  const cv::Matx33d turn = rotZ(-std::atan2(other_centre[1], other_centre[0]));
  R1 = turn * R1;
  R2 = turn * R2;
  const double B = cv::norm(other_centre);

  // Depths searched: around the rig origin (the subject) along the axis.
  const cv::Vec3d origin_rect = R1 * ref.t;  // rig origin in the rectified reference frame
  const double z0 = origin_rect[2];
  if (z0 <= opt.depth_range_m * 0.5)
    return paramError("pairs", "no_overlap", "camera " + ref.id + " does not face the rig origin (the subject)");
  const double zmin = std::max(0.05, z0 - opt.depth_range_m), zmax = z0 + opt.depth_range_m;
  // Matching costs width x height x disparities: large sensors match on a
  // reduced image (auto: at most kMaxDisparities searched), the refinement
  // with the normals brings the detail back.
  constexpr double kMaxDisparities = 384;
  const double f_full = std::sqrt(ref.fx * ref.fy);
  const double downscale =
      opt.downscale > 0 ? opt.downscale : std::max(1.0, f_full * B * (1 / zmin - 1 / zmax) / kMaxDisparities);
  const double f = f_full / downscale;
  info["downscale"] = downscale;
  const int dmin = static_cast<int>(std::floor(f * B / zmax));
  const int ndisp = std::max(16, (static_cast<int>(std::ceil(f * B / zmin)) - dmin + 15) / 16 * 16);

  // Rectified reference image: just large enough for the subject's pixels
  // (mask bounding box, else the frame), plus the SGBM's blind left band.
  const cv::Mat grid = undistortedGrid(ref);
  cv::Rect box(0, 0, ref.width, ref.height);
  if (!ref_mask.empty()) {
    box = cv::boundingRect(ref_mask);
    if (box.area() == 0) return paramError("mask", "no_subject", "camera " + ref.id + ": the mask is empty");
    box &= cv::Rect(box.x - 8, box.y - 8, box.width + 16, box.height + 16);
    box &= cv::Rect(0, 0, ref.width, ref.height);
  }
  double umin = 1e30, umax = -1e30, vmin = 1e30, vmax = -1e30;
  auto extend = [&](int x, int y) {
    const cv::Vec2f g = grid.at<cv::Vec2f>(y, x);
    const cv::Vec3d r = R1 * cv::Vec3d(g[0], g[1], 1);
    if (r[2] <= 0) return;
    umin = std::min(umin, f * r[0] / r[2]), umax = std::max(umax, f * r[0] / r[2]);
    vmin = std::min(vmin, f * r[1] / r[2]), vmax = std::max(vmax, f * r[1] / r[2]);
  };
  for (int x = box.x; x < box.x + box.width; x += 4) extend(x, box.y), extend(x, box.y + box.height - 1);
  for (int y = box.y; y < box.y + box.height; y += 4) extend(box.x, y), extend(box.x + box.width - 1, y);
  const int rw = std::min(static_cast<int>(std::ceil(umax - umin)) + 2 + ndisp, 3 * ref.width);
  const int rh = std::min(static_cast<int>(std::ceil(vmax - vmin)) + 2, 3 * ref.height);
  const double cxr = -umin + ndisp, cyr = -vmin;
  // The other image's principal point shifted by dmin: SGBM searches [0, ndisp)
  // for x_ref - x_other = f B / Z - dmin.
  const cv::Matx33d Pr(f, 0, cxr, 0, f, cyr, 0, 0, 1), Po(f, 0, cxr + dmin, 0, f, cyr, 0, 0, 1);
  info["rectified"] = {{"width", rw}, {"height", rh}, {"focal_px", f}, {"baseline_m", B},
                       {"disparity_offset", dmin}, {"disparities", ndisp}, {"depth_searched_m", {zmin, zmax}}};

  cv::Mat m1x, m1y, m2x, m2y, Lf, Rf;
  cv::initUndistortRectifyMap(cv::Mat(ref.K()), ref.distCoeffs(), cv::Mat(R1), cv::Mat(Pr), cv::Size(rw, rh), CV_32FC1,
                              m1x, m1y);
  cv::initUndistortRectifyMap(cv::Mat(other.K()), other.distCoeffs(), cv::Mat(R2), cv::Mat(Po), cv::Size(rw, rh),
                              CV_32FC1, m2x, m2y);
  cv::remap(ref_image, Lf, m1x, m1y, cv::INTER_LINEAR, cv::BORDER_CONSTANT, cv::Scalar(0));
  cv::remap(other_image, Rf, m2x, m2y, cv::INTER_LINEAR, cv::BORDER_CONSTANT, cv::Scalar(0));
  // Each image scaled by its own bright end (exposures may differ).
  Lf *= 1.0 / percentile(ref_image, ref_mask, 0.995);
  Rf *= 1.0 / percentile(other_image, cv::Mat(), 0.995);
  const double t_rect = msSince(t0);

  // SGBM on 8-bit (what it takes), possibly on a reduced image.
  const auto t1 = std::chrono::steady_clock::now();
  // The window from the pixel footprint on the subject (rig origin's depth).
  const int bs = opt.block_size > 0
                     ? (opt.block_size | 1)
                     : (std::clamp(static_cast<int>(std::lround(opt.block_mm * 1e-3 * f / z0)), 3, 11) | 1);
  info["block_size"] = bs;
  cv::Mat L8, R8;
  Lf.convertTo(L8, CV_8U, 230);
  Rf.convertTo(R8, CV_8U, 230);
  auto sgbm = cv::StereoSGBM::create(0, ndisp, bs, 8 * bs * bs, 32 * bs * bs, opt.lr_max_diff, 31,
                                     opt.uniqueness_ratio, opt.speckle_window, 2, cv::StereoSGBM::MODE_SGBM_3WAY);
  cv::Mat disp16;
  sgbm->compute(L8, R8, disp16);
  cv::Mat disp, valid;
  disp16.convertTo(disp, CV_32F, 1.0 / 16);
  valid = disp16 >= 0;  // SGBM marks failures (incl. the left-right check) below minDisparity
  const cv::Mat lit = Lf > 0.01;  // the reference's unlit or masked-out pixels (1 % of its bright end)
  valid &= lit;
  const cv::Mat sgbm_valid = valid.clone();
  info["sgbm_valid_px"] = cv::countNonZero(valid);
  info["lit_px"] = cv::countNonZero(Lf > 0.01);
  const double t_sgbm = msSince(t1);

  const auto t2 = std::chrono::steady_clock::now();
  refineDisparity(Lf, Rf, disp, valid, opt.refine_window | 1, opt.subpixel_iterations);
  // Mismatches SGBM's checks let through (grazing views, where the two
  // cameras foreshorten the skin differently; occlusion edges) sit far from
  // their neighbours: off by more than outlier_px from the 5x5 median of
  // the valid disparities (a window mostly invalid has an invalid median).
  std::size_t outliers = 0;
  cv::Mat median_kept = valid.clone();
  if (opt.outlier_px > 0) {
    cv::Mat dm = disp.clone(), med;
    dm.setTo(-1e4, valid == 0);
    cv::medianBlur(dm, med, 5);
    const cv::Mat keep = cv::abs(disp - med) <= opt.outlier_px;
    outliers = static_cast<std::size_t>(cv::countNonZero(valid & ~keep));
    valid &= keep;
    median_kept = valid.clone();
  }
  info["outliers_rejected"] = outliers;
  std::size_t region_dropped = 0;
  if (opt.region_step_px > 0 && opt.region_min_fraction > 0) {
    const auto min_px = static_cast<std::size_t>(opt.region_min_fraction * cv::countNonZero(valid));
    region_dropped = dropSmallRegions(disp, valid, opt.region_step_px, std::max<std::size_t>(min_px, 1));
  }
  info["region_dropped"] = region_dropped;
  const double t_refine = msSince(t2);
  if (!opt.debug_dir.empty())
    writeStereoDebug(opt.debug_dir, ref.id, L8, R8, disp, lit, sgbm_valid, median_kept, valid,
                     [&](int uniqueness, int lr, int speckle) {
                       auto s2 = cv::StereoSGBM::create(0, ndisp, bs, 8 * bs * bs, 32 * bs * bs, lr, 31, uniqueness,
                                                        speckle, 2, cv::StereoSGBM::MODE_SGBM_3WAY);
                       cv::Mat d;
                       s2->compute(L8, R8, d);
                       return cv::Mat(d >= 0);
                     },
                     opt, info);

  // Second pass against foreshortening: where the surface is oblique the
  // two views scale the skin differently along the baseline (the
  // disparity's gradient), and a fixed window matches neither. The other
  // image warped by a smooth guess of the first pass's disparities (holes
  // filled from around them) takes that gradient out, and SGBM searches
  // only +-warp_pass_px around the guess; the sum is refined and filtered
  // as above, against the unwarped image.
  std::size_t first_pass_valid = static_cast<std::size_t>(cv::countNonZero(valid));
  info["first_pass_valid_px"] = first_pass_valid;
  info["warp_passes"] = json::array();
  for (int pass = 0; pass < opt.warp_passes && opt.warp_pass_px > 0 && cv::countNonZero(valid) > 0; ++pass) {
    const auto tw = std::chrono::steady_clock::now();
    cv::Mat guess_scale;
    const cv::Mat guess = fillSmooth(disp, valid, lit, 3.0, guess_scale);
    cv::Mat wx(Lf.size(), CV_32F), wy(Lf.size(), CV_32F);
    for (int y = 0; y < Lf.rows; ++y)
      for (int x = 0; x < Lf.cols; ++x) {
        wx.at<float>(y, x) = static_cast<float>(x) - guess.at<float>(y, x);
        wy.at<float>(y, x) = static_cast<float>(y);
      }
    cv::Mat Rwarp, Rw8;
    cv::remap(Rf, Rwarp, wx, wy, cv::INTER_LINEAR, cv::BORDER_CONSTANT, cv::Scalar(0));
    Rwarp.convertTo(Rw8, CV_8U, 230);
    const int nd2 = std::max(16, (2 * static_cast<int>(std::ceil(opt.warp_pass_px)) + 15) / 16 * 16);
    auto sgbm2 = cv::StereoSGBM::create(-nd2 / 2, nd2, bs, 8 * bs * bs, 32 * bs * bs, opt.lr_max_diff, 31,
                                        opt.uniqueness_ratio, opt.speckle_window, 2, cv::StereoSGBM::MODE_SGBM_3WAY);
    cv::Mat d2;
    sgbm2->compute(L8, Rw8, d2);
    cv::Mat disp2;
    d2.convertTo(disp2, CV_32F, 1.0 / 16);
    // Only where the guess rests on matched pixels nearby (its first,
    // 3 px scale: within about 2 mm on the face); further out it is an
    // extrapolation, and what matches there is mostly a wrong match.
    cv::Mat valid2 = (d2 >= -nd2 / 2 * 16) & lit & (guess > 0) & (guess_scale <= 3.0f);
    disp2 += guess;
    refineDisparity(Lf, Rf, disp2, valid2, opt.refine_window | 1, opt.subpixel_iterations);
    std::size_t outliers2 = 0, region2 = 0;
    if (opt.outlier_px > 0) {
      cv::Mat dm = disp2.clone(), med;
      dm.setTo(-1e4, valid2 == 0);
      cv::medianBlur(dm, med, 5);
      const cv::Mat keep = cv::abs(disp2 - med) <= opt.outlier_px;
      outliers2 = static_cast<std::size_t>(cv::countNonZero(valid2 & ~keep));
      valid2 &= keep;
    }
    if (opt.region_step_px > 0 && opt.region_min_fraction > 0) {
      const auto min_px = static_cast<std::size_t>(opt.region_min_fraction * cv::countNonZero(valid2));
      region2 = dropSmallRegions(disp2, valid2, opt.region_step_px, std::max<std::size_t>(min_px, 1));
    }
    info["warp_passes"].push_back({{"searched_px", nd2 / 2},
                         {"valid_px", cv::countNonZero(valid2)},
                         {"outliers_rejected", outliers2},
                         {"region_dropped", region2},
                         {"ms", msSince(tw)}});
    disp = disp2;
    valid = valid2;
  }

  // Onto the reference's own grid: each pixel's ray into the rectified
  // frame, the disparity there (bilinear over four valid neighbours that
  // agree to a pixel), depth along the rectified axis, back to camera z.
  const auto t3 = std::chrono::steady_clock::now();
  out.depth = cv::Mat(ref.height, ref.width, CV_32FC1, cv::Scalar(0));
  std::size_t wanted = 0, got = 0, grazing = 0, unmatched = 0, spread = 0;
  cv::Mat why_dropped;  // debug: on the reference grid, what the triangulation dropped
  if (!opt.debug_dir.empty()) why_dropped = cv::Mat(ref.height, ref.width, CV_8UC3, cv::Scalar(0, 0, 0));
  auto mark = [&](int x, int y, cv::Vec3b c) {
    if (!why_dropped.empty()) why_dropped.at<cv::Vec3b>(y, x) = c;
  };
  const bool check_view = !ref_normals.empty() && opt.max_view_angle_deg > 0 && opt.max_view_angle_deg < 90;
  const double min_cos = std::cos(opt.max_view_angle_deg * M_PI / 180);
  const cv::Vec3d c_ref = ref.centre(), c_other = other.centre();
  for (int y = box.y; y < box.y + box.height; ++y) {
    const cv::Vec2f* g = grid.ptr<cv::Vec2f>(y);
    float* dr = out.depth.ptr<float>(y);
    const std::uint8_t* mr = ref_mask.empty() ? nullptr : ref_mask.ptr<std::uint8_t>(y);
    for (int x = box.x; x < box.x + box.width; ++x) {
      if (mr && !mr[x]) continue;
      ++wanted;
      const cv::Vec3d r = R1 * cv::Vec3d(g[x][0], g[x][1], 1);
      if (r[2] <= 0) continue;
      const double u = f * r[0] / r[2] + cxr, v = f * r[1] / r[2] + cyr;
      const int u0 = static_cast<int>(std::floor(u)), v0 = static_cast<int>(std::floor(v));
      if (u0 < 0 || v0 < 0 || u0 + 1 >= rw || v0 + 1 >= rh) continue;
      if (!valid.at<std::uint8_t>(v0, u0) || !valid.at<std::uint8_t>(v0, u0 + 1) ||
          !valid.at<std::uint8_t>(v0 + 1, u0) || !valid.at<std::uint8_t>(v0 + 1, u0 + 1)) {
        ++unmatched;
        mark(x, y, {0, 0, 255});
        continue;
      }
      const float a = disp.at<float>(v0, u0), b = disp.at<float>(v0, u0 + 1), c = disp.at<float>(v0 + 1, u0),
                  d = disp.at<float>(v0 + 1, u0 + 1);
      if (std::max({a, b, c, d}) - std::min({a, b, c, d}) > 1.0f) {
        ++spread;
        mark(x, y, {0, 255, 255});
        continue;
      }
      const double fu = u - u0, fv = v - v0;
      const double dd = (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv + dmin;
      if (dd <= 0) continue;
      const double zr = f * B / dd;
      const cv::Vec3d p = R1.t() * (r * (zr / r[2]));
      if (p[2] <= 0) continue;
      if (check_view) {
        const cv::Vec3f nm = ref_normals.at<cv::Vec3f>(y, x);  // (z, y, x)
        const cv::Vec3d n(nm[2], nm[1], nm[0]);
        if (cv::norm(n) > 0.5) {
          const cv::Vec3d q = ref.R.t() * (p - ref.t);  // rig frame
          const double nn = cv::norm(n);
          if (n.dot(cv::normalize(c_ref - q)) < min_cos * nn || n.dot(cv::normalize(c_other - q)) < min_cos * nn) {
            ++grazing;
            mark(x, y, {255, 0, 0});
            continue;
          }
        }
      }
      dr[x] = static_cast<float>(p[2]);
      ++got;
      mark(x, y, {160, 160, 160});
    }
  }
  info["grazing_dropped"] = grazing;
  info["unmatched_px"] = unmatched;      // a rectified neighbour without a disparity
  info["spread_dropped"] = spread;       // the four neighbours disagree by more than a pixel
  if (!why_dropped.empty())
    cv::imwrite((std::filesystem::path(opt.debug_dir) / ("triangulate_" + ref.id + ".png")).string(), why_dropped);
  info["valid_fraction"] = wanted ? static_cast<double>(got) / static_cast<double>(wanted) : 0.0;
  info["timing_ms"] = {{"rectify", t_rect}, {"sgbm", t_sgbm}, {"subpixel", t_refine}, {"triangulate", msSince(t3)}};
  if (got == 0)
    return paramError("pairs", "no_overlap",
                      "cameras " + ref.id + " and " + other.id + " do not overlap on the subject (no pixel matched)");
  return out;
}

}  // namespace polarig::geometry
