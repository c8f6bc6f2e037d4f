#include "polarig/common/pattern.h"

#include <cstdio>
#include <string>

namespace polarig {

std::string toString(Polarization p) { return p == Polarization::Cross ? "cross" : "parallel"; }

std::optional<Polarization> parsePolarization(const std::string& s) {
  if (s == "cross") return Polarization::Cross;
  if (s == "parallel") return Polarization::Parallel;
  return std::nullopt;
}

namespace {
constexpr char kAxes[] = {'x', 'y', 'z'};
}

std::string Pattern::name() const {
  switch (kind) {
    case Kind::Dark: return "dark";
    case Kind::Full: return "full";
    case Kind::Gradient: return std::string(1, kAxes[axis]) + (sign > 0 ? "+" : "-");
    case Kind::Point: return "point:" + std::to_string(led);
  }
  return "dark";
}

std::string Pattern::fileToken() const {
  switch (kind) {
    case Kind::Dark: return "dark";
    case Kind::Full: return "full";
    case Kind::Gradient: return std::string(1, kAxes[axis]) + (sign > 0 ? "p" : "m");
    case Kind::Point: return "point" + std::to_string(led);
  }
  return "dark";
}

double Pattern::intensity(const Vec3& w, int led_index) const {
  switch (kind) {
    case Kind::Dark: return 0.0;
    case Kind::Full: return 1.0;
    case Kind::Gradient: {
      const double a = w[static_cast<std::size_t>(axis)];
      return sign > 0 ? (a + 1.0) / 2.0 : (1.0 - a) / 2.0;
    }
    case Kind::Point: return led_index == led ? 1.0 : 0.0;
  }
  return 0.0;
}

std::vector<float> Pattern::intensities(const std::vector<Vec3>& leds) const {
  std::vector<float> out(leds.size());
  for (std::size_t i = 0; i < leds.size(); ++i)
    out[i] = static_cast<float>(intensity(leds[i], static_cast<int>(i)));
  return out;
}

Result<Pattern> parsePattern(const std::string& s, int led_count) {
  auto bad = [&](const std::string& why) {
    return paramError("pattern", "unknown_pattern", "unknown light pattern \"" + s + "\": " + why);
  };
  if (s == "dark") return Pattern::dark();
  if (s == "full") return Pattern::full();
  if (s.size() == 2 && (s[1] == '+' || s[1] == '-')) {
    for (int a = 0; a < 3; ++a)
      if (s[0] == kAxes[a]) return Pattern::gradient(a, s[1] == '+' ? 1 : -1);
    return bad("the axis must be x, y or z");
  }
  if (s.rfind("point:", 0) == 0) {
    const std::string num = s.substr(6);
    if (num.empty() || num.size() > 6 || num.find_first_not_of("0123456789") != std::string::npos)
      return bad("point:N needs an LED index");
    const int n = std::stoi(num);
    if (n >= led_count)
      return bad("the rig has " + std::to_string(led_count) + " LEDs (0.." +
                 std::to_string(led_count - 1) + ")");
    return Pattern::point(n);
  }
  return bad("expected dark, full, x+, x-, y+, y-, z+, z- or point:N");
}

std::string ShotSpec::fileStem(int index) const {
  char idx[16];
  std::snprintf(idx, sizeof idx, "%02d", index);
  return std::string(idx) + "_" + pattern.fileToken() + "_" + toString(polarization);
}

}  // namespace polarig
