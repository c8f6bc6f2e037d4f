#include "polarig/sim/world.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace polarig::sim {
namespace {

double fractionOf(Polarization p) { return p == Polarization::Parallel ? 1.0 : 0.0; }

double progress(TimeNs now, TimeNs start, TimeNs duration) {
  if (duration <= 0) return now >= start ? 1.0 : 0.0;
  return std::clamp(static_cast<double>(now - start) / static_cast<double>(duration), 0.0, 1.0);
}

// Adds `w` of `p`, merging equal patterns so that blends of blends stay short.
void addComponent(std::vector<LightComponent>& out, const Pattern& p, double w) {
  if (w <= 0.0) return;
  for (auto& c : out)
    if (c.pattern == p) {
      c.weight += w;
      return;
    }
  out.push_back({p, w});
}

// sim.head.skin: true (the defaults), false, or an object of SkinParams'
// keys (README.md "Skin"); a key it does not know or a value out of range is
// an error naming it (a misspelt key would otherwise render another head).
SkinParams parseSkin(const nlohmann::json& j) {
  SkinParams s;
  if (j.is_boolean()) {
    s.enabled = j.get<bool>();
    return s;
  }
  if (!j.is_object()) throw std::invalid_argument("sim.head.skin must be true, false or an object");
  s.enabled = true;
  auto num = [&](const char* key, double& out, double lo, double hi) {
    if (!j.contains(key)) return;
    if (!j.at(key).is_number()) throw std::invalid_argument(std::string("sim.head.skin.") + key + " must be a number");
    out = j.at(key).get<double>();
    if (!(out >= lo && out <= hi))
      throw std::invalid_argument(std::string("sim.head.skin.") + key + " must be in [" + std::to_string(lo) + ", " +
                                  std::to_string(hi) + "]");
  };
  auto range = [&](const char* key, double& lo_out, double& hi_out, double lo, double hi) {
    if (!j.contains(key)) return;
    const auto& v = j.at(key);
    if (!v.is_array() || v.size() != 2 || !v[0].is_number() || !v[1].is_number())
      throw std::invalid_argument(std::string("sim.head.skin.") + key + " must be [min, max]");
    const double a = v[0].get<double>(), b = v[1].get<double>();
    if (!(a >= lo && b <= hi && a <= b))
      throw std::invalid_argument(std::string("sim.head.skin.") + key + " must be [min, max] with min <= max within [" +
                                  std::to_string(lo) + ", " + std::to_string(hi) + "]");
    lo_out = a;
    hi_out = b;
  };
  for (auto it = j.begin(); it != j.end(); ++it) {
    static const char* const known[] = {"enabled", "wrinkle_um", "wrinkle_mm", "pore_depth_um", "pore_radius_mm",
                                        "pore_spacing_mm", "subsurface_mm", "specular_albedo", "specular_exponent"};
    if (std::find_if(std::begin(known), std::end(known), [&](const char* k) { return it.key() == k; }) ==
        std::end(known))
      throw std::invalid_argument("sim.head.skin." + it.key() + " is not a skin option");
  }
  if (j.contains("enabled")) {
    if (!j.at("enabled").is_boolean()) throw std::invalid_argument("sim.head.skin.enabled must be a boolean");
    s.enabled = j.at("enabled").get<bool>();
  }
  num("wrinkle_um", s.wrinkle_um, 0, 500);
  range("wrinkle_mm", s.wrinkle_min_mm, s.wrinkle_max_mm, 0.05, 20);
  num("pore_depth_um", s.pore_depth_um, 0, 500);
  num("pore_radius_mm", s.pore_radius_mm, 0.02, 1);
  num("pore_spacing_mm", s.pore_spacing_mm, 0.2, 10);
  num("subsurface_mm", s.subsurface_mm, 0, 10);
  range("specular_albedo", s.specular_albedo_min, s.specular_albedo_max, 0, 1);
  range("specular_exponent", s.specular_exponent_min, s.specular_exponent_max, 1, 1000);
  if (s.pore_radius_mm * 3 > s.pore_spacing_mm)
    throw std::invalid_argument("sim.head.skin.pore_radius_mm must be at most a third of pore_spacing_mm");
  return s;
}

}  // namespace

World::World(Clock& clock, std::vector<Vec3> leds, const nlohmann::json& options)
    : clock_(clock), leds_(std::move(leds)) {
  if (options.is_object() && options.contains("head")) {
    const auto& h = options.at("head");
    if (h.contains("shape")) {
      const std::string shape = h.at("shape").get<std::string>();
      if (shape == "face") head_.shape = HeadShape::Face;
      else if (shape == "ellipsoid") head_.shape = HeadShape::Ellipsoid;
      else throw std::invalid_argument("sim.head.shape must be \"face\" or \"ellipsoid\" (is \"" + shape + "\")");
    }
    head_.supersample = h.value("supersample", head_.supersample);
    if (head_.supersample < 0 || head_.supersample > 8)
      throw std::invalid_argument("sim.head.supersample must be 0..8");
    if (h.contains("semi_axes")) head_.semi_axes = h.at("semi_axes").get<Vec3>();
    head_.bump_deg = h.value("bump_deg", head_.bump_deg);
    head_.specular_exponent = h.value("specular_exponent", head_.specular_exponent);
    head_.point_scale = h.value("point_scale", head_.point_scale);
    if (h.contains("skin")) head_.skin = parseSkin(h.at("skin"));
  }
  if (options.is_object()) head_.seed = options.value("seed", head_.seed);
}

LightState World::lightAtLocked(TimeNs t) const {
  // Latest change at or before t; before all retained history, the state the
  // oldest retained change started from (exact while history has not wrapped).
  const LightEvent* e = nullptr;
  for (auto it = light_.rbegin(); it != light_.rend(); ++it)
    if (it->t <= t) {
      e = &*it;
      break;
    }
  if (!e) {
    if (light_.empty()) return {{{Pattern::dark(), 1.0}}, true};
    return {light_.front().before, true};
  }
  const double a = progress(t, e->t, e->settle_ns);
  LightState s;
  s.settled = a >= 1.0;
  addComponent(s.components, e->pattern, a);
  for (const auto& c : e->before) addComponent(s.components, c.pattern, (1.0 - a) * c.weight);
  return s;
}

LightState World::lightAt(TimeNs t) const {
  std::lock_guard<std::mutex> g(mutex_);
  return lightAtLocked(t);
}

void World::recordPattern(const Pattern& pattern, std::vector<float> intensities, TimeNs t,
                          TimeNs settle_ns) {
  std::lock_guard<std::mutex> g(mutex_);
  LightEvent e;
  e.t = t;
  e.settle_ns = settle_ns;
  e.pattern = pattern;
  e.intensities = std::move(intensities);
  e.before = lightAtLocked(t).components;
  // Drop negligible leftovers of long-gone patterns and renormalise.
  std::erase_if(e.before, [](const LightComponent& c) { return c.weight < 1e-6; });
  double sum = 0;
  for (const auto& c : e.before) sum += c.weight;
  if (sum > 0)
    for (auto& c : e.before) c.weight /= sum;
  light_.push_back(std::move(e));
  if (light_.size() > kHistory) light_.pop_front();
}

PolarizerState World::polarizerAtLocked(TimeNs t) const {
  const MoveEvent* e = nullptr;
  for (auto it = moves_.rbegin(); it != moves_.rend(); ++it)
    if (it->t <= t) {
      e = &*it;
      break;
    }
  if (!e) {
    if (moves_.empty()) return {Polarization::Cross, 0.0, true};
    const MoveEvent& first = moves_.front();
    return {first.target, first.f_start, false};
  }
  const double goal = fractionOf(e->target);
  const bool already_there = !e->stuck && std::abs(e->f_start - goal) < 1e-12;
  double p = already_there ? 1.0 : progress(t, e->t, e->switch_ns);
  // A stuck move jams halfway: visibly wrong in both states.
  if (e->stuck) p = std::min(p, 0.5);
  PolarizerState s;
  s.target = e->target;
  s.specular_fraction = e->f_start + (goal - e->f_start) * p;
  s.in_position = !e->stuck && p >= 1.0;
  return s;
}

PolarizerState World::polarizerAt(TimeNs t) const {
  std::lock_guard<std::mutex> g(mutex_);
  return polarizerAtLocked(t);
}

void World::recordMove(Polarization target, TimeNs t, TimeNs switch_ns, bool stuck) {
  std::lock_guard<std::mutex> g(mutex_);
  MoveEvent e;
  e.t = t;
  e.switch_ns = switch_ns;
  e.target = target;
  e.stuck = stuck;
  e.f_start = polarizerAtLocked(t).specular_fraction;
  moves_.push_back(e);
  if (moves_.size() > kHistory) moves_.pop_front();
}

int World::addTriggerListener(TriggerListener listener) {
  std::lock_guard<std::mutex> g(bus_mutex_);
  const int token = next_token_++;
  listeners_[token] = std::move(listener);
  return token;
}

void World::removeTriggerListener(int token) {
  std::lock_guard<std::mutex> g(bus_mutex_);
  listeners_.erase(token);
}

void World::broadcastTrigger(TimeNs t) {
  std::lock_guard<std::mutex> g(bus_mutex_);
  ++pulses_;
  for (auto& [token, l] : listeners_) l(t);
}

}  // namespace polarig::sim
