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
// Skin relief lives on this sphere of directions: a point p carries the
// relief of q = kSkinSphere p/|p| (both shapes are star-shaped about the
// origin), so the relief's scales are millimetres on a 90 mm sphere and stretch
// with the head's radius and obliquity where the surface departs from it.
constexpr double kSkinSphere = 0.09;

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
  if (params.skin.enabled) {
    // A generator of its own: the default head's waves stay as they are.
    const SkinParams& k = params.skin;
    std::uint64_t skin_rng = params.seed * 0x9E3779B97F4A7C15ull + 0x5C1;
    const int kWrinkles = 24;
    wrinkles_ = makeWaves<Wave>(skin_rng, kWrinkles, k.wrinkle_min_mm * 1e-3, k.wrinkle_max_mm * 1e-3, 0,
                                k.wrinkle_um * 1e-6 / std::sqrt(kWrinkles / 2.0));
    skin_ks_waves_ = makeWaves<Wave>(skin_rng, 6, 0.008, 0.04, 0, 1.0 / std::sqrt(6.0 / 2.0));
    skin_m_waves_ = makeWaves<Wave>(skin_rng, 6, 0.008, 0.04, 0, 1.0 / std::sqrt(6.0 / 2.0));
    // Bound on the height (the ray refinement's bracket): every wave at its
    // crest, and two pores of the deepest kind overlapping.
    skin_fine_bound_m_ = 2 * 1.5 * k.pore_depth_um * 1e-6;
    for (const auto& w : wrinkles_) skin_fine_bound_m_ += std::abs(w.amplitude);
    skin_bound_m_ = skin_fine_bound_m_;
    for (const auto& w : bumps_) skin_bound_m_ += std::abs(w.amplitude);
  }
}

bool sensorPreset(const std::string& name, SensorParams& out) {
  if (name == "machine-vision") {
    out = SensorParams{};
    return true;
  }
  if (name == "stills-14bit") {
    // A full-frame stills camera at base ISO, of the class Digital Emily used
    // (Canon 1D Mark III): 14 bit, about 65 000 e- full well at 4 e-/DN
    // (today's machine-vision preset: 16 000), 2 DN (8 e-) read noise.
    // Typical values for such a sensor, not a measured camera.
    out = SensorParams{14, 512, 4, 2};
    return true;
  }
  return false;
}

double HeadModel::baseField(const Vec3& point) const {
  if (params_.shape == HeadShape::Face) return faceField(point);
  const Vector3d p = toEigen(point);
  const double len = p.norm();
  if (len < 1e-9) return -1;
  return len - 1.0 / (p / len).cwiseQuotient(toEigen(params_.semi_axes)).norm();
}

Vec3 HeadModel::baseFieldGradient(const Vec3& point) const {
  constexpr double h = 1e-6;
  Vec3 g{};
  for (std::size_t a = 0; a < 3; ++a) {
    Vec3 lo = point, hi = point;
    lo[a] -= h;
    hi[a] += h;
    g[a] = (baseField(hi) - baseField(lo)) / (2 * h);
  }
  return g;
}

double HeadModel::skinHeight(const Vec3& point, bool blurred, double grad_q[3]) const {
  const SkinParams& k = params_.skin;
  const Vector3d p = toEigen(point);
  const Vector3d q = kSkinSphere * p.normalized();
  const double s = blurred ? k.subsurface_mm * 1e-3 : 0.0;
  double h = 0;
  Vector3d g = Vector3d::Zero();
  // Waves: with skin the 3-40 mm bumps are displaced too (truth stays
  // consistent); a Gaussian blur of sigma s scales each by exp(-k^2 s^2 / 2).
  for (const auto* waves : {&bumps_, &wrinkles_})
    for (const auto& w : *waves) {
      const double k2 = w.kx * w.kx + w.ky * w.ky + w.kz * w.kz;
      const double a = w.amplitude * (s > 0 ? std::exp(-0.5 * k2 * s * s) : 1.0);
      const double arg = w.kx * q.x() + w.ky * q.y() + w.kz * q.z() + w.phase;
      h += a * std::sin(arg);
      if (grad_q) g += a * std::cos(arg) * Vector3d(w.kx, w.ky, w.kz);
    }
  // Pores: Gaussian dimples of sigma r, at most one per cell of a 3D grid of
  // spacing S, kept where the cell's random point lies within S/2 of the
  // reference sphere and moved radially onto it. Blurred: a 2D Gaussian of
  // sigma s turns depth A, sigma r into depth A r^2 / (r^2 + s^2), sigma
  // sqrt(r^2 + s^2). Cut at 3 sigma (1 % of the depth).
  if (k.pore_depth_um > 0) {
    const double S = k.pore_spacing_mm * 1e-3, r = k.pore_radius_mm * 1e-3;
    const double se2 = r * r + s * s;
    const double cut2 = 9 * se2;
    const int reach = static_cast<int>(std::ceil(3 * std::sqrt(se2) / S));
    const Vector3d cell = (q / S).array().floor();
    for (int dz = -reach; dz <= reach; ++dz)
      for (int dy = -reach; dy <= reach; ++dy)
        for (int dx = -reach; dx <= reach; ++dx) {
          const std::int64_t cx = static_cast<std::int64_t>(cell.x()) + dx, cy = static_cast<std::int64_t>(cell.y()) + dy,
                             cz = static_cast<std::int64_t>(cell.z()) + dz;
          // A cell whose every point is farther than S/2 from the sphere holds no pore.
          const Vector3d mid = (Vector3d(static_cast<double>(cx), static_cast<double>(cy), static_cast<double>(cz)) +
                                Vector3d::Constant(0.5)) * S;
          if (std::abs(mid.norm() - kSkinSphere) > S * (0.5 + 0.8661)) continue;
          std::uint64_t st = cellHash(cx, cy, cz, params_.seed ^ 0x9013E5);
          const Vector3d c = Vector3d(cx + uniform01(st), cy + uniform01(st), cz + uniform01(st)) * S;
          const double depth = k.pore_depth_um * 1e-6 * (0.5 + uniform01(st));
          const double cn = c.norm();
          if (std::abs(cn - kSkinSphere) >= S / 2) continue;
          const Vector3d d = q - c * (kSkinSphere / cn);
          const double d2 = d.squaredNorm();
          if (d2 > cut2) continue;
          const double a = depth * (r * r / se2) * std::exp(-0.5 * d2 / se2);
          h -= a;
          g += (a / se2) * d;
        }
  }
  if (grad_q) {
    grad_q[0] = g.x();
    grad_q[1] = g.y();
    grad_q[2] = g.z();
  }
  return h;
}

// The displaced surface G(p) = baseField(p) - height(p) = 0, met along the ray
// near the shape's own hit at distance t0: from a point outside the relief's
// bracket, steps of G / L (L bounds |grad G|, so no crossing is stepped over)
// but at least a tenth of the finest feature, then bisection to 1e-10 m.
bool HeadModel::refineSkinHit(const Vec3& origin, const Vec3& dir, double t0, Vec3& hit) const {
  const SkinParams& k = params_.skin;
  const Vector3d o = toEigen(origin), d = toEigen(dir).normalized();
  double slope = 0;  // bound on |grad height| in p (q is at most ~1.3x p's scale here)
  for (const auto* waves : {&bumps_, &wrinkles_})
    for (const auto& w : *waves) slope += std::abs(w.amplitude) * std::sqrt(w.kx * w.kx + w.ky * w.ky + w.kz * w.kz);
  slope += 2 * 1.5 * k.pore_depth_um * 1e-6 / (k.pore_radius_mm * 1e-3);
  // |grad baseField| stays below ~1.3 on the ellipsoid, ~2.5 on the face;
  // the relief's q-gradient maps to p's scaled by kSkinSphere / |p| < 1.3.
  const double lip = (params_.shape == HeadShape::Face ? 2.5 : 1.3) + 1.3 * slope;
  const double min_step = 0.1 * std::min(k.wrinkle_min_mm, k.pore_radius_mm) * 1e-3;
  const Vector3d p0 = o + t0 * d;
  const Vec3 g0 = baseFieldGradient({p0.x(), p0.y(), p0.z()});
  const double rate = std::max(0.02, std::abs(g0[0] * d.x() + g0[1] * d.y() + g0[2] * d.z()));
  auto G = [&](double t) {
    const Vector3d p = o + t * d;
    const Vec3 pv{p.x(), p.y(), p.z()};
    return baseField(pv) - skinHeight(pv, false, nullptr);
  };
  // The bracket: the smooth 3-40 mm waves' height at the shape's hit, plus
  // the fine relief's bound and a margin for the waves' change across it;
  // if its start is not outside after all, the bound of every wave at once.
  double hb = 0;
  {
    const Vector3d q = kSkinSphere * p0.normalized();
    for (const auto& w : bumps_) hb += w.amplitude * std::sin(w.kx * q.x() + w.ky * q.y() + w.kz * q.z() + w.phase);
  }
  const double reach = skin_fine_bound_m_ + 2e-5 + 0.1 * (skin_bound_m_ - skin_fine_bound_m_);
  // From t (outside) to t_end: the first crossing, or false.
  auto march = [&](double t, double t_end) {
    double gt = G(t);
    if (gt <= 0) return false;
    while (t < t_end) {
      const double tn = t + std::max(gt / lip, min_step);
      const double gn = G(tn);
      if (gn <= 0) {
        // Regula falsi with the Illinois weighting, to 1e-10 m.
        double lo = t, hi = tn, glo = gt, ghi = gn;
        int side = 0;
        for (int i = 0; i < 60 && hi - lo > 1e-10; ++i) {
          const double mid = glo > ghi ? lo + (hi - lo) * glo / (glo - ghi) : 0.5 * (lo + hi);
          const double gm = G(mid);
          if (gm > 0) {
            lo = mid, glo = gm;
            if (side == 1) ghi *= 0.5;
            side = 1;
          } else {
            hi = mid, ghi = gm;
            if (side == -1) glo *= 0.5;
            side = -1;
          }
          if (std::abs(gm) < 1e-11) {
            hi = mid;  // on the surface to far below a nanometre
            break;
          }
        }
        const Vector3d p = o + hi * d;
        hit = {p.x(), p.y(), p.z()};
        return true;
      }
      t = tn;
      gt = gn;
    }
    return false;
  };
  if (march(std::max(0.0, t0 - (hb + reach) / rate), t0 + (reach - hb) / rate)) return true;
  const double bracket = (skin_bound_m_ + 1e-5) / rate;
  return march(std::max(0.0, t0 - bracket), t0 + bracket);
}

int HeadModel::supersample() const {
  if (params_.supersample > 0) return params_.supersample;
  // Skin relief has detail near the pixel scale: 3 x 3 rays integrate it
  // (a point sample would alias it), as on the face.
  return params_.shape == HeadShape::Face || params_.skin.enabled ? 3 : 1;
}

bool HeadModel::intersect(const Vec3& origin, const Vec3& dir, Vec3& hit) const {
  if (params_.skin.enabled) {
    // The shape's own hit, then the displaced surface near it.
    Vec3 base;
    if (!intersectShape(origin, dir, base)) return false;
    const double t0 = std::sqrt((base[0] - origin[0]) * (base[0] - origin[0]) + (base[1] - origin[1]) * (base[1] - origin[1]) +
                                (base[2] - origin[2]) * (base[2] - origin[2]));
    return refineSkinHit(origin, dir, t0, hit);
  }
  return intersectShape(origin, dir, hit);
}

bool HeadModel::intersectShape(const Vec3& origin, const Vec3& dir, Vec3& hit) const {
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

SurfaceSample HeadModel::sample(const Vec3& point) const { return sample(point, true); }

SurfaceSample HeadModel::sample(const Vec3& point, bool diffuse_normal) const {
  const Vector3d p = toEigen(point);
  if (params_.skin.enabled) {
    // The displaced surface's normal: the gradient of G = baseField - height,
    // height(p) = h(kSkinSphere p/|p|), so grad_p = (kSkinSphere/|p|)(I - w w^T) grad_q.
    const SkinParams& k = params_.skin;
    const Vector3d gf = toEigen(baseFieldGradient(point));
    const double len = p.norm();
    const Vector3d w = p / len;
    auto normalOf = [&](bool blurred) {
      double gq[3];
      skinHeight(point, blurred, gq);
      Vector3d g(gq[0], gq[1], gq[2]);
      g = (kSkinSphere / len) * (g - g.dot(w) * w);
      return Vector3d(gf - g);
    };
    Vector3d n = normalOf(false);
    const Vector3d nd =
        k.subsurface_mm > 0 && diffuse_normal ? normalOf(true).normalized() : Vector3d(n.normalized());
    if (detail_) {
      const Vector3d n0 = n.normalized();
      const Vector3d grad = toEigen(detail_->heightGradient(point));
      n = n0 - (grad - grad.dot(n0) * n0);
    }
    n.normalize();
    const Vector3d q = kSkinSphere * w;
    auto unit = [&](const std::vector<Wave>& waves) { return 0.5 + 0.5 * std::tanh(waveSum(waves, q)); };
    SurfaceSample out;
    out.normal = {n.x(), n.y(), n.z()};
    out.diffuse_normal = {nd.x(), nd.y(), nd.z()};
    out.albedo = albedoAt(point);
    out.specular = k.specular_albedo_min + (k.specular_albedo_max - k.specular_albedo_min) * unit(skin_ks_waves_);
    out.exponent = std::exp(std::log(k.specular_exponent_min) +
                            (std::log(k.specular_exponent_max) - std::log(k.specular_exponent_min)) * unit(skin_m_waves_));
    return out;
  }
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
  out.diffuse_normal = out.normal;
  out.exponent = params_.specular_exponent;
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
  const bool skin = head.params().skin.enabled;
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
          Vector3d n_sum = Vector3d::Zero(), nd_sum = Vector3d::Zero();
          double a_sum = 0, s_sum = 0, m_sum = 0;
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
              // The blurred relief is smooth at the pixel scale: its
              // normal is the centre ray's (saves most of the cost).
              const SurfaceSample sub = head.sample({q.x(), q.y(), q.z()}, false);
              n_sum += toEigen(sub.normal);
              nd_sum += toEigen(sub.diffuse_normal);
              a_sum += sub.albedo;
              s_sum += sub.specular;
              m_sum += sub.exponent;
              ++count;
            }
          if (count > 0) {
            n_sum.normalize();
            nd_sum.normalize();
            s.normal = {n_sum.x(), n_sum.y(), n_sum.z()};
            if (!skin || head.params().skin.subsurface_mm <= 0) s.diffuse_normal = {nd_sum.x(), nd_sum.y(), nd_sum.z()};
            s.albedo = a_sum / count;
            s.specular = s_sum / count;
            s.exponent = m_sum / count;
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
        if (skin) {
          p.dnx.push_back(static_cast<float>(s.diffuse_normal[0]));
          p.dny.push_back(static_cast<float>(s.diffuse_normal[1]));
          p.dnz.push_back(static_cast<float>(s.diffuse_normal[2]));
          p.exponent.push_back(static_cast<float>(s.exponent));
        }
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
  if (skin) {
    take(&CameraView::dnx, v.dnx);
    take(&CameraView::dny, v.dny);
    take(&CameraView::dnz, v.dnz);
    take(&CameraView::exponent, v.exponent);
  }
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
  // With skin the diffuse response sees its own (blurred) normal and every
  // pixel has its own exponent.
  const bool skin = !view.dnx.empty();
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
        const Vector3d nd = skin ? Vector3d(view.dnx[i], view.dny[i], view.dnz[i]) : nn;
        const double mi = skin ? view.exponent[i] : m;
        const Vector3d v(view.vx[i], view.vy[i], view.vz[i]);
        const Vector3d r = 2 * nn.dot(v) * nn - v;
        if (model.occluded({view.px[i], view.py[i], view.pz[i]}, wl)) continue;
        out.diffuse[i] = static_cast<float>(view.albedo[i] * std::max(0.0, nd.dot(w)) * k);
        out.specular[i] = static_cast<float>(view.specular[i] * std::pow(std::max(0.0, r.dot(w)), mi) * k);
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
  const double c0 = (m + 1) / (m + 2);
  for (std::size_t i = 0; i < n; ++i) {
    const Vector3d nn(view.nx[i], view.ny[i], view.nz[i]);
    const Vector3d nd = skin ? Vector3d(view.dnx[i], view.dny[i], view.dnz[i]) : nn;
    const double c = skin ? (view.exponent[i] + 1.0) / (view.exponent[i] + 2.0) : c0;
    const Vector3d v(view.vx[i], view.vy[i], view.vz[i]);
    const Vector3d r = 2 * nn.dot(v) * nn - v;
    out.diffuse[i] = static_cast<float>(view.albedo[i] * (a + (2.0 / 3.0) * b.dot(nd)));
    out.specular[i] = static_cast<float>(view.specular[i] * (a + c * b.dot(r)));
  }
  return out;
}

}  // namespace polarig::sim
