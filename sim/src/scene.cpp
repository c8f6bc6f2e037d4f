#include "polarig/sim/scene.h"

#include <algorithm>
#include <cmath>
#include <thread>
#include <utility>

#include <Eigen/Dense>

#include "polarig/sim/lens.h"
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

// --- The face ---------------------------------------------------------------
// A star-shaped surface around the origin: along each unit direction w the
// surface lies at radius R(w) = ellipsoid radius + relief, the relief a sum of
// compact bumps placed by the (x, y) of the ellipsoid point (face front, +z).
// Each bump is amp (1 - q)^3 for q = ((x-cx)/rx)^2 + ((y-cy)/ry)^2 < 1: C2, so
// the normals are smooth. Measured on an adult face, roughly (metres).
struct FaceBump {
  double cx, cy, rx, ry, amp;
};
constexpr FaceBump kFaceBumps[] = {
    {0.000, 0.002, 0.011, 0.034, 0.011},    // nose dorsum, from the bridge down
    {0.000, -0.022, 0.013, 0.013, 0.015},   // nose tip
    {0.012, -0.027, 0.008, 0.007, 0.004},   // alae, right and left
    {-0.012, -0.027, 0.008, 0.007, 0.004},
    {0.032, 0.022, 0.021, 0.015, -0.011},   // eye sockets
    {-0.032, 0.022, 0.021, 0.015, -0.011},
    {0.032, 0.021, 0.012, 0.008, 0.006},    // eyeballs under the lids
    {-0.032, 0.021, 0.012, 0.008, 0.006},
    {0.028, 0.043, 0.027, 0.011, 0.005},    // brow ridge
    {-0.028, 0.043, 0.027, 0.011, 0.005},
    {0.046, -0.008, 0.026, 0.022, 0.006},   // cheekbones
    {-0.046, -0.008, 0.026, 0.022, 0.006},
    {0.000, -0.046, 0.022, 0.008, 0.005},   // upper lip
    {0.000, -0.059, 0.019, 0.008, 0.006},   // lower lip
    {0.000, -0.052, 0.025, 0.0028, -0.0025},  // the line between the lips
    {0.000, -0.060, 0.046, 0.042, 0.008},   // the muzzle: maxilla and mandible under the mouth
    {0.000, -0.086, 0.024, 0.017, 0.011},   // chin
    {0.000, -0.069, 0.020, 0.007, -0.003},  // the fold above the chin
};
constexpr double kFaceMaxRelief = 0.03;  // bounds the sum of the bumps, metres
constexpr double kFaceMinStep = 5e-5;     // ray-march floor: thinner than any feature

double faceRelief(double x, double y) {
  double h = 0;
  for (const FaceBump& b : kFaceBumps) {
    const double u = (x - b.cx) / b.rx, v = (y - b.cy) / b.ry;
    const double q = u * u + v * v;
    if (q < 1) {
      const double r = 1 - q;
      h += b.amp * r * r * r;
    }
  }
  return h;
}

// Smoothstep of t over [a, b].
double smoothstep(double a, double b, double t) {
  const double x = std::clamp((t - a) / (b - a), 0.0, 1.0);
  return x * x * (3 - 2 * x);
}

// Ray-ellipsoid entry and exit; false on a miss.
bool ellipsoidSpan(const Vector3d& ax, const Vector3d& origin, const Vector3d& dir, double& t0, double& t1) {
  const Vector3d o = origin.cwiseQuotient(ax), d = dir.cwiseQuotient(ax);
  const double a = d.squaredNorm(), b = 2 * o.dot(d), c = o.squaredNorm() - 1;
  const double disc = b * b - 4 * a * c;
  if (a <= 0 || disc < 0) return false;
  const double sq = std::sqrt(disc);
  t0 = (-b - sq) / (2 * a);
  t1 = (-b + sq) / (2 * a);
  return t1 > 0;
}

}  // namespace

// f(p) = |p| - R(p/|p|): negative inside. Not a distance, but its gradient
// stays below about 2.5 in magnitude, so 0.35 f is a safe ray-march step.
double HeadModel::faceField(const Vec3& point) const {
  const Vector3d p = toEigen(point);
  const double len = p.norm();
  if (len < 1e-9) return -1;
  const Vector3d w = p / len;
  const Vector3d ax = toEigen(params_.semi_axes);
  const double base = 1.0 / w.cwiseQuotient(ax).norm();  // ellipsoid radius along w
  const Vector3d e = base * w;                             // the ellipsoid point
  // Only the front carries the face (the back shares its x, y).
  const double front = smoothstep(0.25, 0.55, w.z());
  const double relief = front > 0 ? front * faceRelief(e.x(), e.y()) : 0.0;
  return len - (base + relief);
}

HeadModel::HeadModel(const HeadParams& params, std::shared_ptr<const SurfaceDetail> detail)
    : params_(params), detail_(std::move(detail)) {
  std::uint64_t rng = params.seed * 0x2545F4914F6CDD1Dull + 17;
  const int kBumps = 12;
  // Per-wave tilt chosen so the summed tilt has RMS about bump_deg.
  const double slope = std::tan(params.bump_deg * M_PI / 180.0) / std::sqrt(kBumps / 2.0);
  bumps_ = makeWaves<Wave>(rng, kBumps, 0.003, 0.04, slope, 0);
  albedo_waves_ = makeWaves<Wave>(rng, 6, 0.015, 0.08, 0, 1.0 / std::sqrt(6.0 / 2.0));
  specular_waves_ = makeWaves<Wave>(rng, 6, 0.01, 0.06, 0, 1.0 / std::sqrt(6.0 / 2.0));
}

int HeadModel::supersample() const {
  if (params_.supersample > 0) return params_.supersample;
  return params_.shape == HeadShape::Face ? 3 : 1;
}

bool HeadModel::intersect(const Vec3& origin, const Vec3& dir, Vec3& hit) const {
  if (params_.shape == HeadShape::Face) {
    // March inside the bounding ellipsoid with steps of 0.35 f (never below
    // kFaceMinStep), then refine the sign change by bisection to 1e-10 m.
    const Vector3d o = toEigen(origin), d = toEigen(dir).normalized();
    const Vector3d bound = toEigen(params_.semi_axes).array() + kFaceMaxRelief;
    double t0 = 0, t1 = 0;
    if (!ellipsoidSpan(bound, o, d, t0, t1)) return false;
    double t = std::max(t0, 0.0);
    auto f = [&](double s) {
      const Vector3d p = o + s * d;
      return faceField({p.x(), p.y(), p.z()});
    };
    double ft = f(t);
    if (ft <= 0) return false;  // starts inside: not a camera ray
    while (t < t1) {
      const double tn = t + std::max(0.35 * ft, kFaceMinStep);
      const double fn = f(tn);
      if (fn <= 0) {
        double lo = t, hi = tn;
        for (int i = 0; i < 60 && hi - lo > 1e-10; ++i) {
          const double mid = 0.5 * (lo + hi);
          (f(mid) > 0 ? lo : hi) = mid;
        }
        const Vector3d p = o + hi * d;
        hit = {p.x(), p.y(), p.z()};
        return true;
      }
      t = tn;
      ft = fn;
    }
    return false;
  }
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

Vec3 HeadModel::shapeNormal(const Vec3& point) const {
  const Vector3d p = toEigen(point);
  Vector3d n0;
  if (params_.shape == HeadShape::Face) {
    // Gradient of the field by central differences (double: ~1e-9 accurate).
    constexpr double h = 1e-6;
    for (int a = 0; a < 3; ++a) {
      Vec3 lo = point, hi = point;
      lo[static_cast<std::size_t>(a)] -= h;
      hi[static_cast<std::size_t>(a)] += h;
      n0[a] = faceField(hi) - faceField(lo);
    }
    n0.normalize();
  } else {
    const Vector3d ax = toEigen(params_.semi_axes);
    n0 = p.cwiseQuotient(ax.cwiseProduct(ax)).normalized();
  }
  return {n0.x(), n0.y(), n0.z()};
}

bool HeadModel::occluded(const Vec3& point, const Vec3& dir) const {
  if (params_.shape != HeadShape::Face) return false;
  // Leave the surface along the shape normal first, then march toward the
  // light until the bounding ellipsoid is left; any f <= 0 on the way blocks.
  const Vector3d n = toEigen(shapeNormal(point));
  const Vector3d d = toEigen(dir).normalized();
  if (n.dot(d) <= 0) return true;  // below the horizon: attached shadow
  const Vector3d o = toEigen(point) + 2e-4 * n;
  const Vector3d bound = toEigen(params_.semi_axes).array() + kFaceMaxRelief;
  double t0 = 0, t1 = 0;
  if (!ellipsoidSpan(bound, o, d, t0, t1)) return false;
  double t = 0;
  while (t < t1) {
    const Vector3d p = o + t * d;
    const double f = faceField({p.x(), p.y(), p.z()});
    if (f <= 0) return true;
    t += std::max(0.35 * f, kFaceMinStep);
  }
  return false;
}

double HeadModel::albedoAt(const Vec3& point) const {
  const Vector3d p = toEigen(point);
  if (params_.shape == HeadShape::Face) {
    // Skin: smooth blotches, value noise at pore to mottle scale (0.4-3.2 mm,
    // matchable by stereo at about 0.35 mm per pixel) and freckles.
    double albedo = 0.5 + 0.08 * std::clamp(waveSum(albedo_waves_, p), -1.0, 1.0);
    double cell = 0.0004;
    for (int octave = 0; octave < 4; ++octave, cell *= 2) {
      const Vector3d q = p / cell;
      const Vector3d c = q.array().floor();
      const Vector3d f = q - c;
      const Vector3d s = f.array() * f.array() * (3 - 2 * f.array());
      double v = 0;
      for (int corner = 0; corner < 8; ++corner) {
        const int dx = corner & 1, dy = (corner >> 1) & 1, dz = (corner >> 2) & 1;
        std::uint64_t h = cellHash(static_cast<std::int64_t>(c.x()) + dx, static_cast<std::int64_t>(c.y()) + dy,
                                   static_cast<std::int64_t>(c.z()) + dz, params_.seed + 101 + octave);
        const double r = uniform01(h) - 0.5;
        v += r * (dx ? s.x() : 1 - s.x()) * (dy ? s.y() : 1 - s.y()) * (dz ? s.z() : 1 - s.z());
      }
      albedo += 0.09 * v;
    }
    // Freckles: at most one per 3 mm cell, 0.3-1.05 mm radius.
    constexpr double kCell = 0.003;
    const Vector3d cell3 = (p / kCell).array().floor();
    const std::uint64_t h = cellHash(static_cast<std::int64_t>(cell3.x()), static_cast<std::int64_t>(cell3.y()),
                                     static_cast<std::int64_t>(cell3.z()), params_.seed ^ 0xF4EC);
    if ((h & 0xFF) < 90) {
      std::uint64_t st = h;
      const double r = 0.0003 + 0.00075 * uniform01(st);  // stays inside its cell
      const Vector3d centre =
          (cell3 + Vector3d(0.5 + 0.15 * (2 * uniform01(st) - 1), 0.5 + 0.15 * (2 * uniform01(st) - 1),
                            0.5 + 0.15 * (2 * uniform01(st) - 1))) * kCell;
      const double d = (p - centre).norm() / r;
      if (d < 1) albedo -= (0.12 + 0.1 * uniform01(st)) * (1 - d * d);
    }
    return std::clamp(albedo, 0.3, 0.8);
  }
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
  return std::clamp(albedo, 0.3, 0.8);
}

SurfaceSample HeadModel::sample(const Vec3& point) const {
  const Vector3d p = toEigen(point);
  const Vector3d n0 = toEigen(shapeNormal(point));
  // Bump: n = normalize(n0 - tangential gradient of the height field).
  Vector3d grad = Vector3d::Zero();
  for (const auto& w : bumps_) {
    const double c = w.amplitude * std::cos(w.kx * p.x() + w.ky * p.y() + w.kz * p.z() + w.phase);
    grad += c * Vector3d(w.kx, w.ky, w.kz);
  }
  if (detail_) grad += toEigen(detail_->heightGradient(point));
  const Vector3d n = (n0 - (grad - grad.dot(n0) * n0)).normalized();
  SurfaceSample out;
  out.normal = {n.x(), n.y(), n.z()};
  out.albedo = albedoAt(point);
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
  const LensModel lens{cal.distortion};
  const Vector3d c0 = centre;
  const int ss = head.supersample();
  // Rows interleaved over all cores (open() of a large camera), then concatenated.
  const int bands = std::clamp(static_cast<int>(std::thread::hardware_concurrency()), 1, 16);
  std::vector<CameraView> parts(static_cast<std::size_t>(bands));
  auto castRows = [&](int band) {
    CameraView& p = parts[static_cast<std::size_t>(band)];
    for (int y = band; y < cal.height; y += bands)
      for (int x = 0; x < cal.width; ++x) {
        // OpenCV convention: integer pixel coordinates are pixel centres; the
        // lens bends the ray of the ideal point that distorts onto the pixel.
        double xn = 0, yn = 0;
        if (!lens.undistort((x - cal.cx) / cal.fx, (y - cal.cy) / cal.fy, xn, yn)) continue;
        const Vector3d d = (R.transpose() * Vector3d(xn, yn, 1.0)).normalized();
        Vec3 hit;
        if (!head.intersect(origin, {d.x(), d.y(), d.z()}, hit)) continue;
        SurfaceSample s = head.sample(hit);
        if (ss > 1) {
          // The pixel's footprint: ss x ss rays met on the tangent plane at
          // the centre hit (exact to second order in the footprint), their
          // material averaged, as the pixel integrates it (grazing views
          // stretch the footprint; stereo sees each camera's own average).
          const Vector3d h(hit[0], hit[1], hit[2]);
          const Vector3d n0 = toEigen(head.shapeNormal(hit));
          Vector3d n_sum = Vector3d::Zero();
          double a_sum = 0, s_sum = 0;
          int count = 0;
          for (int j = 0; j < ss; ++j)
            for (int i = 0; i < ss; ++i) {
              const double u = x - 0.5 + (i + 0.5) / ss, w = y - 0.5 + (j + 0.5) / ss;
              double xs = 0, ys = 0;
              if (!lens.undistort((u - cal.cx) / cal.fx, (w - cal.cy) / cal.fy, xs, ys)) continue;
              const Vector3d ds = R.transpose() * Vector3d(xs, ys, 1.0);
              const double den = ds.dot(n0);
              if (den > -1e-9) continue;  // the tangent plane is edge-on to this ray
              const Vector3d q = c0 + ((h - c0).dot(n0) / den) * ds;
              const SurfaceSample sub = head.sample({q.x(), q.y(), q.z()});
              n_sum += toEigen(sub.normal);
              a_sum += sub.albedo;
              s_sum += sub.specular;
              ++count;
            }
          if (count > 0) {
            n_sum.normalize();
            s.normal = {n_sum.x(), n_sum.y(), n_sum.z()};
            s.albedo = a_sum / count;
            s.specular = s_sum / count;
          }
        }
        p.pixel.push_back(static_cast<std::uint32_t>(y * cal.width + x));
        p.px.push_back(static_cast<float>(hit[0]));
        p.py.push_back(static_cast<float>(hit[1]));
        p.pz.push_back(static_cast<float>(hit[2]));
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
  take(&CameraView::px, v.px);
  take(&CameraView::py, v.py);
  take(&CameraView::pz, v.pz);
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
  return shade(view, pattern, leds, HeadModel(head));
}

Shading shade(const CameraView& view, const Pattern& pattern, const std::vector<Vec3>& leds,
              const HeadModel& model) {
  const HeadParams& head = model.params();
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
    const Vec3 wl{w.x(), w.y(), w.z()};
    // A shadow ray per pixel against the shape (cast shadows; the convex
    // ellipsoid has none). Split over the cores: this runs in prepareTake.
    const int bands = std::clamp(static_cast<int>(std::thread::hardware_concurrency()), 1, 16);
    auto band = [&](int b) {
      for (std::size_t i = static_cast<std::size_t>(b); i < n; i += static_cast<std::size_t>(bands)) {
        const Vector3d nn(view.nx[i], view.ny[i], view.nz[i]);
        const Vector3d v(view.vx[i], view.vy[i], view.vz[i]);
        const Vector3d r = 2 * nn.dot(v) * nn - v;
        if (model.occluded({view.px[i], view.py[i], view.pz[i]}, wl)) continue;
        out.diffuse[i] = static_cast<float>(view.albedo[i] * std::max(0.0, nn.dot(w)) * k);
        out.specular[i] = static_cast<float>(view.specular[i] * std::pow(std::max(0.0, r.dot(w)), m) * k);
      }
    };
    if (head.shape == HeadShape::Ellipsoid) {
      for (int b = 0; b < bands; ++b) band(b);  // no shadow rays: no threads
    } else {
      std::vector<std::thread> workers;
      for (int b = 1; b < bands; ++b) workers.emplace_back(band, b);
      band(0);
      for (auto& t : workers) t.join();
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
