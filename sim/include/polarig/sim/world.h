// The simulated physical world that every "sim" back end shares: the head on
// the stage, the LED sphere, what the lights showed and where the polarizer
// was, kept as a short timestamped history so that a camera can ask after the
// fact what was physically true at the instant its exposure started. It also
// carries the trigger bus: a sim trigger's pulse reaches every sim camera.
// Thread-safety: thread-safe (one mutex for the history, one for the bus).
#pragma once

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <deque>
#include <functional>
#include <map>
#include <mutex>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/clock.h"
#include "polarig/common/pattern.h"

namespace polarig::sim {

// The head's macro shape: the plain ellipsoid, or a face on it (README.md).
enum class HeadShape { Ellipsoid, Face };

// Skin-scale detail of the head (options "head": {"skin": {...}}, README.md
// "Skin"), off unless enabled: fine wrinkles and pores as a real displacement
// of the surface, a subsurface blur of the diffuse response, and a varying
// specular albedo and Phong exponent.
struct SkinParams {
  bool enabled = false;
  double wrinkle_um = 15;                  // RMS height of the fine wrinkles, micrometres
  double wrinkle_min_mm = 0.6;             // their wavelengths, log-uniform in [min, max]
  double wrinkle_max_mm = 2.0;
  double pore_depth_um = 40;               // depth of a pore (a Gaussian dimple), micrometres
  double pore_radius_mm = 0.15;            // its Gaussian sigma
  double pore_spacing_mm = 1.0;            // one pore per cell of this size on the reference sphere
  double subsurface_mm = 0.5;              // Gaussian sigma of the diffuse response's blur (0: none)
  double specular_albedo_min = 0.04;       // ks, varying over 8-40 mm
  double specular_albedo_max = 0.2;
  double specular_exponent_min = 15;       // Phong m, log-varying over 8-40 mm
  double specular_exponent_max = 80;
};

// The procedural head and its material (options "head": {...}, see README.md).
struct HeadParams {
  HeadShape shape = HeadShape::Ellipsoid;
  Vec3 semi_axes{0.075, 0.10, 0.09};  // ellipsoid at the origin, metres (x, y, z)
  int supersample = 0;                // n x n rays per pixel for the texture; 0: 1 ellipsoid, 3 face
  double bump_deg = 3.0;              // RMS tilt of the surface detail
  double specular_exponent = 40.0;    // Phong lobe exponent m
  double point_scale = 1.0;           // k: a point:N LED's intensity vs the full sphere
  std::uint64_t seed = 1;             // surface detail, albedo and freckles
  SkinParams skin;                    // off by default
};

// One pattern's share of what the lights emit at an instant.
struct LightComponent {
  Pattern pattern;
  double weight = 1.0;
};

// What the LED sphere emitted at an instant: a blend of patterns (weights sum
// to 1). Mid-settle it is old and new pattern mixed linearly in time.
struct LightState {
  std::vector<LightComponent> components;
  bool settled = true;
};

// Where the analyzer was at an instant. specular_fraction is 0 at cross, 1 at
// parallel, in between while moving (or when stuck halfway).
struct PolarizerState {
  Polarization target = Polarization::Cross;
  double specular_fraction = 0.0;
  bool in_position = true;
};

class World {
 public:
  using TriggerListener = std::function<void(TimeNs)>;
  static constexpr std::size_t kHistory = 64;  // changes kept per device role

  // `options` is the rig config's "sim" object; unknown keys are ignored,
  // wrongly typed ones throw (config loading, caught in main), as does an
  // unknown head.shape (std::invalid_argument).
  World(Clock& clock, std::vector<Vec3> leds, const nlohmann::json& options = {});

  Clock& clock() const { return clock_; }
  const std::vector<Vec3>& leds() const { return leds_; }
  const HeadParams& head() const { return head_; }

  // The light started showing `pattern` at `t`; fully shown from t + settle.
  void recordPattern(const Pattern& pattern, std::vector<float> intensities, TimeNs t,
                     TimeNs settle_ns);
  LightState lightAt(TimeNs t) const;

  // The polarizer started moving to `target` at `t`; arrives at t + switch.
  // A stuck move stops halfway and never reports in position.
  void recordMove(Polarization target, TimeNs t, TimeNs switch_ns, bool stuck);
  PolarizerState polarizerAt(TimeNs t) const;

  // Trigger bus. Listeners are called on the firing thread, under the bus
  // lock, so removeTriggerListener() returning means no call is running.
  int addTriggerListener(TriggerListener listener);
  void removeTriggerListener(int token);
  void broadcastTrigger(TimeNs t);
  // Pulses broadcast so far (a listener sees its own pulse counted). The sim
  // board moves once per pulse during a calibration take.
  std::uint64_t pulses() const { return pulses_.load(); }

 private:
  struct LightEvent {
    TimeNs t = 0;
    TimeNs settle_ns = 0;
    Pattern pattern;
    std::vector<float> intensities;       // as commanded, kept for the record
    std::vector<LightComponent> before;   // what was showing at t
  };
  struct MoveEvent {
    TimeNs t = 0;
    TimeNs switch_ns = 0;
    Polarization target = Polarization::Cross;
    bool stuck = false;
    double f_start = 0.0;  // specular fraction at t
  };
  LightState lightAtLocked(TimeNs t) const;
  PolarizerState polarizerAtLocked(TimeNs t) const;

  Clock& clock_;
  std::vector<Vec3> leds_;
  HeadParams head_;

  mutable std::mutex mutex_;
  std::deque<LightEvent> light_;
  std::deque<MoveEvent> moves_;

  std::mutex bus_mutex_;
  std::atomic<std::uint64_t> pulses_{0};
  std::map<int, TriggerListener> listeners_;
  int next_token_ = 1;
};

}  // namespace polarig::sim
