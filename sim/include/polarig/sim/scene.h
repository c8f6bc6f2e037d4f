// What a simulated camera sees: the procedural head, ray cast once per camera
// (CameraView), and the noiseless diffuse and specular images of a light
// pattern under the continuous-sphere lighting model of sim/README.md.
// Thread-safety: reentrant (immutable after construction).
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "polarig/common/pattern.h"
#include "polarig/drivers/camera.h"
#include "polarig/sim/world.h"

namespace polarig::sim {

// Surface properties at a point on the head.
struct SurfaceSample {
  Vec3 normal{0, 0, 1};  // unit, rig frame, with the fine detail
  double albedo = 0.5;   // diffuse, in [0.3, 0.8]
  double specular = 0.1; // specular albedo ks, in [0.05, 0.2]
  // With skin (HeadParams::skin): the normal the diffuse response sees (the
  // relief blurred by subsurface scattering) and the local Phong exponent.
  // Without: `normal` and HeadParams::specular_exponent.
  Vec3 diffuse_normal{0, 0, 1};
  double exponent = 40;
};

// A camera's sensor (sim/README.md "Sensor"): what a preset fixes. The
// camera's own params override each field.
struct SensorParams {
  int bit_depth = 12;
  int black_level = 64;
  double electrons_per_dn = 4;
  double read_noise_dn = 2;
};
// "machine-vision" (today's default: 12 bit, 16 ke- full well) or "stills-14bit"
// (a stills camera of the Digital Emily class: 14 bit, 4x the full well);
// false for any other name.
bool sensorPreset(const std::string& name, SensorParams& out);

// Fine relief added on top of the head's shape (a hook for detail modules
// of tests): a height field along the normal, given by its gradient in
// the rig frame (metres per metre). It tilts the normals (bump mapping); it
// does not move the surface, so it must stay well below a pixel in height.
// The built-in skin relief (HeadParams::skin) is a real displacement instead.
class SurfaceDetail {
 public:
  virtual ~SurfaceDetail() = default;
  virtual Vec3 heightGradient(const Vec3& point) const = 0;
};

// The head: a macro shape (HeadShape) with procedural bumps and material.
// The surface is what every caller needs: where a ray meets it (intersect),
// what is there (sample: normal, albedo, specular), the shape's own normal
// without detail (shapeNormal), and whether the way out toward a distant
// light is blocked by the head itself (occluded).
class HeadModel {
 public:
  explicit HeadModel(const HeadParams& params, std::shared_ptr<const SurfaceDetail> detail = nullptr);
  const HeadParams& params() const { return params_; }
  // Nearest hit of the ray origin + s * dir (s > 0); false on a miss.
  bool intersect(const Vec3& origin, const Vec3& dir, Vec3& hit) const;
  SurfaceSample sample(const Vec3& point) const;
  // Without `diffuse_normal` the skin's blurred normal is not evaluated
  // (diffuse_normal = normal): for sub-pixel samples of a smooth field.
  SurfaceSample sample(const Vec3& point, bool diffuse_normal) const;
  Vec3 shapeNormal(const Vec3& point) const;
  // True when the ray from the surface point `point` toward unit `dir` meets
  // the head again (a cast shadow). The ellipsoid is convex: never.
  bool occluded(const Vec3& point, const Vec3& dir) const;
  // Rays per pixel side for the texture (HeadParams::supersample resolved).
  int supersample() const;

 private:
  struct Wave {
    double kx, ky, kz, phase, amplitude;
  };
  bool intersectShape(const Vec3& origin, const Vec3& dir, Vec3& hit) const;  // without skin relief
  double faceField(const Vec3& p) const;  // < 0 inside the face shape
  double albedoAt(const Vec3& p) const;
  // The shape's star-shaped field |p| - R(p/|p|) (both shapes) and its
  // gradient; with skin the surface is its zero set minus the relief height.
  double baseField(const Vec3& p) const;
  Vec3 baseFieldGradient(const Vec3& p) const;
  // Skin relief at the direction w = p/|p| (evaluated on the reference sphere
  // q = kSkinSphere w): height in metres and its gradient in q; `blurred`
  // is the relief under the subsurface blur.
  double skinHeight(const Vec3& p, bool blurred, double grad_q[3]) const;
  bool refineSkinHit(const Vec3& origin, const Vec3& dir, double t0, Vec3& hit) const;
  HeadParams params_;
  std::shared_ptr<const SurfaceDetail> detail_;
  std::vector<Wave> bumps_, albedo_waves_, specular_waves_;
  std::vector<Wave> wrinkles_, skin_ks_waves_, skin_m_waves_;
  double skin_bound_m_ = 0;       // bound on |relief height|
  double skin_fine_bound_m_ = 0;  // the same without the 3-40 mm waves
};

// Per-pixel geometry of one camera, for the pixels that see the head
// (structure of arrays, `pixel[i]` the row-major pixel index of entry i). Each
// pixel centre's ray goes through the calibration's lens distortion.
struct CameraView {
  int width = 0;
  int height = 0;
  std::vector<std::uint32_t> pixel;
  std::vector<float> px, py, pz;  // the surface point seen, rig frame, metres
  std::vector<float> nx, ny, nz;  // true normal, rig frame
  std::vector<float> vx, vy, vz;  // unit vector from the surface toward the camera
  std::vector<float> albedo, specular;
  // With skin only (empty otherwise): the diffuse response's normal and the
  // per-pixel Phong exponent (SurfaceSample).
  std::vector<float> dnx, dny, dnz;
  std::vector<float> exponent;

  static CameraView build(const HeadModel& head, const drivers::CameraCalibration& cal);
  std::size_t size() const { return pixel.size(); }
};

// Noiseless radiance of one pattern at each CameraView entry, before the
// polarizer: a cross frame sees diffuse/2, a parallel one diffuse/2 + specular.
struct Shading {
  std::vector<float> diffuse;
  std::vector<float> specular;
};

// `head` is needed for point LEDs (cast shadows of a non-convex shape).
Shading shade(const CameraView& view, const Pattern& pattern, const std::vector<Vec3>& leds,
              const HeadModel& head);
Shading shade(const CameraView& view, const Pattern& pattern, const std::vector<Vec3>& leds,
              const HeadParams& head);

}  // namespace polarig::sim
