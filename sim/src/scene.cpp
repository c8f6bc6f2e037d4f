#include "polarig/sim/scene.h"

#include <algorithm>
#include <cmath>
#include <thread>
#include <utility>

#include <Eigen/Dense>

#include "random.h"

namespace polarig::sim {
namespace {

using Eigen::Vector3d;

Vector3d toEigen(const Vec3& v) { return {v[0], v[1], v[2]}; }

// Sinusoids with random directions and log-uniform wavelengths in
// [lambda_min, lambda_max]; `slope` scales amplitude * |k| (a tilt) when set,
// otherwise `amplitude` is the plain value amplitude.
template <typename Wave>
std::vector<Wave> makeWaves(std::uint64_t& rng, int count, double lambda_min, double lambda_max,
                            double slope, double amplitude) {
  std::vector<Wave> waves;
  for (int i = 0; i < count; ++i) {
    Vector3d d;
    do {
      d = {2 * uniform01(rng) - 1, 2 * uniform01(rng) - 1, 2 * uniform01(rng) - 1};
    } while (d.squaredNorm() > 1.0 || d.squaredNorm() < 1e-4);
    d.normalize();
    const double lambda = lambda_min * std::pow(lambda_max / lambda_min, uniform01(rng));
    const double k = 2 * M_PI / lambda;
    const double a = slope > 0 ? slope / k : amplitude;
    waves.push_back({d.x() * k, d.y() * k, d.z() * k, 2 * M_PI * uniform01(rng), a});
  }
  return waves;
}

// Sum of the waves' values in roughly [-1, 1] (normalised by their count).
template <typename Wave>
double waveSum(const std::vector<Wave>& waves, const Vector3d& p) {
  double s = 0;
  for (const auto& w : waves) s += w.amplitude * std::sin(w.kx * p.x() + w.ky * p.y() + w.kz * p.z() + w.phase);
  return s;
}

// Hash of an integer cell, for freckles.
std::uint64_t cellHash(std::int64_t x, std::int64_t y, std::int64_t z, std::uint64_t seed) {
  std::uint64_t s = seed ^ (static_cast<std::uint64_t>(x) * 0x9E3779B97F4A7C15ull) ^
                    (static_cast<std::uint64_t>(y) * 0xC2B2AE3D27D4EB4Full) ^
                    (static_cast<std::uint64_t>(z) * 0x165667B19E3779F9ull);
  return splitmix64(s);
}

constexpr double kFreckleCell = 0.006;  // metres

}  // namespace

HeadModel::HeadModel(const HeadParams& params) : params_(params) {
  std::uint64_t rng = params.seed * 0x2545F4914F6CDD1Dull + 17;
  const int kBumps = 12;
  // Per-wave tilt chosen so the summed tilt has RMS about bump_deg.
  const double slope = std::tan(params.bump_deg * M_PI / 180.0) / std::sqrt(kBumps / 2.0);
  bumps_ = makeWaves<Wave>(rng, kBumps, 0.003, 0.04, slope, 0);
  albedo_waves_ = makeWaves<Wave>(rng, 6, 0.015, 0.08, 0, 1.0 / std::sqrt(6.0 / 2.0));
  specular_waves_ = makeWaves<Wave>(rng, 6, 0.01, 0.06, 0, 1.0 / std::sqrt(6.0 / 2.0));
}

bool HeadModel::intersect(const Vec3& origin, const Vec3& dir, Vec3& hit) const {
  // Scale space so the ellipsoid is the unit sphere, then solve the quadratic.
  const Vector3d ax = toEigen(params_.semi_axes);
  const Vector3d o = toEigen(origin).cwiseQuotient(ax);
  const Vector3d d = toEigen(dir).cwiseQuotient(ax);
  const double a = d.squaredNorm();
  const double b = 2 * o.dot(d);
  const double c = o.squaredNorm() - 1;
  const double disc = b * b - 4 * a * c;
  if (a <= 0 || disc < 0) return false;
  const double sq = std::sqrt(disc);
  double s = (-b - sq) / (2 * a);
  if (s <= 0) s = (-b + sq) / (2 * a);
  if (s <= 0) return false;
  const Vector3d p = toEigen(origin) + s * toEigen(dir);
  hit = {p.x(), p.y(), p.z()};
  return true;
}

SurfaceSample HeadModel::sample(const Vec3& point) const {
  const Vector3d p = toEigen(point);
  const Vector3d ax = toEigen(params_.semi_axes);
  const Vector3d n0 = p.cwiseQuotient(ax.cwiseProduct(ax)).normalized();
  // Bump: n = normalize(n0 - tangential gradient of the height field).
  Vector3d grad = Vector3d::Zero();
  for (const auto& w : bumps_) {
    const double c = w.amplitude * std::cos(w.kx * p.x() + w.ky * p.y() + w.kz * p.z() + w.phase);
    grad += c * Vector3d(w.kx, w.ky, w.kz);
  }
  const Vector3d n = (n0 - (grad - grad.dot(n0) * n0)).normalized();

  double albedo = 0.55 + 0.15 * std::clamp(waveSum(albedo_waves_, p), -1.0, 1.0);
  // Freckles: at most one per cell, kept inside its cell so one lookup suffices.
  const Vector3d cell = (p / kFreckleCell).array().floor();
  const std::uint64_t h = cellHash(static_cast<std::int64_t>(cell.x()), static_cast<std::int64_t>(cell.y()),
                                   static_cast<std::int64_t>(cell.z()), params_.seed);
  if ((h & 0xFF) < 40) {
    std::uint64_t s = h;
    const double r = kFreckleCell * (0.1 + 0.15 * uniform01(s));
    const Vector3d centre =
        (cell + Vector3d(0.5 + 0.2 * (2 * uniform01(s) - 1), 0.5 + 0.2 * (2 * uniform01(s) - 1),
                         0.5 + 0.2 * (2 * uniform01(s) - 1))) * kFreckleCell;
    const double d = (p - centre).norm() / r;
    if (d < 1) albedo -= 0.25 * (1 - d * d);
  }
  SurfaceSample out;
  out.normal = {n.x(), n.y(), n.z()};
  out.albedo = std::clamp(albedo, 0.3, 0.8);
  out.specular = std::clamp(0.125 + 0.075 * waveSum(specular_waves_, p), 0.05, 0.2);
  return out;
}

CameraView CameraView::build(const HeadModel& head, const drivers::CameraCalibration& cal) {
  CameraView v;
  v.width = cal.width;
  v.height = cal.height;
  Eigen::Matrix3d R;
  R << cal.rotation[0], cal.rotation[1], cal.rotation[2], cal.rotation[3], cal.rotation[4],
      cal.rotation[5], cal.rotation[6], cal.rotation[7], cal.rotation[8];
  const Vector3d t(cal.translation[0], cal.translation[1], cal.translation[2]);
  const Vector3d centre = -R.transpose() * t;  // camera centre in the rig frame
  const Vec3 origin{centre.x(), centre.y(), centre.z()};
  // Rows interleaved over all cores (open() of a large camera), then concatenated.
  const int bands = std::clamp(static_cast<int>(std::thread::hardware_concurrency()), 1, 16);
  std::vector<CameraView> parts(static_cast<std::size_t>(bands));
  auto castRows = [&](int band) {
    CameraView& p = parts[static_cast<std::size_t>(band)];
    for (int y = band; y < cal.height; y += bands)
      for (int x = 0; x < cal.width; ++x) {
        // OpenCV convention: integer pixel coordinates are pixel centres.
        const Vector3d d_cam((x - cal.cx) / cal.fx, (y - cal.cy) / cal.fy, 1.0);
        const Vector3d d = (R.transpose() * d_cam).normalized();
        Vec3 hit;
        if (!head.intersect(origin, {d.x(), d.y(), d.z()}, hit)) continue;
        const SurfaceSample s = head.sample(hit);
        p.pixel.push_back(static_cast<std::uint32_t>(y * cal.width + x));
        p.nx.push_back(static_cast<float>(s.normal[0]));
        p.ny.push_back(static_cast<float>(s.normal[1]));
        p.nz.push_back(static_cast<float>(s.normal[2]));
        p.vx.push_back(static_cast<float>(-d.x()));
        p.vy.push_back(static_cast<float>(-d.y()));
        p.vz.push_back(static_cast<float>(-d.z()));
        p.albedo.push_back(static_cast<float>(s.albedo));
        p.specular.push_back(static_cast<float>(s.specular));
      }
  };
  std::vector<std::thread> workers;
  for (int b = 1; b < bands; ++b) workers.emplace_back(castRows, b);
  castRows(0);
  for (auto& w : workers) w.join();
  // Interleaved bands: sort entries by pixel index so the frame pass walks
  // memory in order.
  std::size_t total = 0;
  for (const auto& p : parts) total += p.size();
  std::vector<std::pair<std::uint32_t, std::uint32_t>> order;  // (pixel, index in its part)
  order.reserve(total);
  for (std::size_t b = 0; b < parts.size(); ++b)
    for (std::size_t i = 0; i < parts[b].size(); ++i)
      order.emplace_back(parts[b].pixel[i], static_cast<std::uint32_t>(i));
  std::vector<std::uint8_t> part_of;
  part_of.reserve(total);
  for (std::size_t b = 0; b < parts.size(); ++b) part_of.insert(part_of.end(), parts[b].size(), static_cast<std::uint8_t>(b));
  std::vector<std::size_t> idx(total);
  for (std::size_t k = 0; k < total; ++k) idx[k] = k;
  std::sort(idx.begin(), idx.end(), [&](std::size_t a, std::size_t b) { return order[a].first < order[b].first; });
  auto take = [&](std::vector<float> CameraView::*field, std::vector<float>& out) {
    out.resize(total);
    for (std::size_t k = 0; k < total; ++k) {
      const std::size_t j = idx[k];
      out[k] = (parts[part_of[j]].*field)[order[j].second];
    }
  };
  v.pixel.resize(total);
  for (std::size_t k = 0; k < total; ++k) v.pixel[k] = order[idx[k]].first;
  take(&CameraView::nx, v.nx);
  take(&CameraView::ny, v.ny);
  take(&CameraView::nz, v.nz);
  take(&CameraView::vx, v.vx);
  take(&CameraView::vy, v.vy);
  take(&CameraView::vz, v.vz);
  take(&CameraView::albedo, v.albedo);
  take(&CameraView::specular, v.specular);
  return v;
}

Shading shade(const CameraView& view, const Pattern& pattern, const std::vector<Vec3>& leds,
              const HeadParams& head) {
  const std::size_t n = view.size();
  Shading out;
  out.diffuse.assign(n, 0.0f);
  out.specular.assign(n, 0.0f);
  const double m = head.specular_exponent;
  if (pattern.kind == Pattern::Kind::Dark) return out;

  if (pattern.kind == Pattern::Kind::Point) {
    // One LED as a distant point source of strength k (README.md).
    if (pattern.led < 0 || static_cast<std::size_t>(pattern.led) >= leds.size()) return out;
    const Vector3d w = toEigen(leds[static_cast<std::size_t>(pattern.led)]).normalized();
    const double k = head.point_scale;
    for (std::size_t i = 0; i < n; ++i) {
      const Vector3d nn(view.nx[i], view.ny[i], view.nz[i]);
      const Vector3d v(view.vx[i], view.vy[i], view.vz[i]);
      const Vector3d r = 2 * nn.dot(v) * nn - v;
      out.diffuse[i] = static_cast<float>(view.albedo[i] * std::max(0.0, nn.dot(w)) * k);
      out.specular[i] = static_cast<float>(view.specular[i] * std::pow(std::max(0.0, r.dot(w)), m) * k);
    }
    return out;
  }

  // Affine patterns I(w) = a + b.w over a continuous sphere of LEDs, in closed
  // form (README.md): diffuse albedo*(a + 2/3 b.n), specular ks*(a + (m+1)/(m+2) b.r).
  double a = 1.0;
  Vector3d b = Vector3d::Zero();
  if (pattern.kind == Pattern::Kind::Gradient) {
    a = 0.5;
    b[pattern.axis] = 0.5 * pattern.sign;
  }
  const double c = (m + 1) / (m + 2);
  for (std::size_t i = 0; i < n; ++i) {
    const Vector3d nn(view.nx[i], view.ny[i], view.nz[i]);
    const Vector3d v(view.vx[i], view.vy[i], view.vz[i]);
    const Vector3d r = 2 * nn.dot(v) * nn - v;
    out.diffuse[i] = static_cast<float>(view.albedo[i] * (a + (2.0 / 3.0) * b.dot(nn)));
    out.specular[i] = static_cast<float>(view.specular[i] * (a + c * b.dot(r)));
  }
  return out;
}

}  // namespace polarig::sim
