// Internal: what a set of shots allows, as linear combinations of the
// dark-subtracted shot images (every map's numerator is one), plus the shots
// the motion check compares. Thread-safety: reentrant (plain values).
#pragma once

#include <array>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/reconstruction/reconstruct.h"

namespace polarig::reconstruction::detail {

struct Term {
  int buf = 0;    // index into Plan::bufs
  float c = 0;    // coefficient
};
using Lin = std::vector<Term>;

enum class DiffuseMethod { None, Gradient, Points };

struct MotionCheck {
  int axis = 0;
  Polarization polarization = Polarization::Cross;
  int plus = -1, minus = -1, full = -1;  // shot indices (into the ShotFrame vector)
};

struct Plan {
  int dark = -1;                 // shot index of the dark frame, -1: use black_level
  std::vector<int> bufs;         // shot indices converted to float, in buffer order
  Lin full_cross;                // full-on cross (mean of the full shot and the pair sums)
  DiffuseMethod diffuse = DiffuseMethod::None;
  std::array<Lin, 3> diffuse_num;   // numerator of n_d (or g for point lights)
  std::vector<int> point_bufs;   // point lights: each must be above noise
  bool specular = false;
  Lin specular_full;             // S_full
  std::array<Lin, 3> specular_num;  // numerator of r
  std::vector<MotionCheck> motion;
  nlohmann::json methods = nlohmann::json::object();
  nlohmann::json skipped = nlohmann::json::object();
  nlohmann::json unused = nlohmann::json::array();
};

// Errors: InvalidParams naming what is missing when no map can be made.
Result<Plan> makePlan(const std::vector<ShotFrame>& shots, const std::vector<Vec3>& leds);

}  // namespace polarig::reconstruction::detail
