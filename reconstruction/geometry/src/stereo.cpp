// Stereo depth: rectification, SGBM with its left-right check, a gradient
// (Lucas-Kanade) refinement of the disparities on a window, triangulation
// onto the reference camera's own pixel grid.
#include <algorithm>
#include <chrono>
#include <cmath>

#include <opencv2/calib3d.hpp>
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
  valid &= Lf > 0.01;  // the reference's unlit or masked-out pixels (1 % of its bright end)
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
  if (opt.outlier_px > 0) {
    cv::Mat dm = disp.clone(), med;
    dm.setTo(-1e4, valid == 0);
    cv::medianBlur(dm, med, 5);
    const cv::Mat keep = cv::abs(disp - med) <= opt.outlier_px;
    outliers = static_cast<std::size_t>(cv::countNonZero(valid & ~keep));
    valid &= keep;
  }
  info["outliers_rejected"] = outliers;
  std::size_t region_dropped = 0;
  if (opt.region_step_px > 0 && opt.region_min_fraction > 0) {
    const auto min_px = static_cast<std::size_t>(opt.region_min_fraction * cv::countNonZero(valid));
    region_dropped = dropSmallRegions(disp, valid, opt.region_step_px, std::max<std::size_t>(min_px, 1));
  }
  info["region_dropped"] = region_dropped;
  const double t_refine = msSince(t2);

  // Onto the reference's own grid: each pixel's ray into the rectified
  // frame, the disparity there (bilinear over four valid neighbours that
  // agree to a pixel), depth along the rectified axis, back to camera z.
  const auto t3 = std::chrono::steady_clock::now();
  out.depth = cv::Mat(ref.height, ref.width, CV_32FC1, cv::Scalar(0));
  std::size_t wanted = 0, got = 0, grazing = 0;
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
          !valid.at<std::uint8_t>(v0 + 1, u0) || !valid.at<std::uint8_t>(v0 + 1, u0 + 1))
        continue;
      const float a = disp.at<float>(v0, u0), b = disp.at<float>(v0, u0 + 1), c = disp.at<float>(v0 + 1, u0),
                  d = disp.at<float>(v0 + 1, u0 + 1);
      if (std::max({a, b, c, d}) - std::min({a, b, c, d}) > 1.0f) continue;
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
            continue;
          }
        }
      }
      dr[x] = static_cast<float>(p[2]);
      ++got;
    }
  }
  info["grazing_dropped"] = grazing;
  info["valid_fraction"] = wanted ? static_cast<double>(got) / static_cast<double>(wanted) : 0.0;
  info["timing_ms"] = {{"rectify", t_rect}, {"sgbm", t_sgbm}, {"subpixel", t_refine}, {"triangulate", msSince(t3)}};
  if (got == 0)
    return paramError("pairs", "no_overlap",
                      "cameras " + ref.id + " and " + other.id + " do not overlap on the subject (no pixel matched)");
  return out;
}

}  // namespace polarig::geometry
