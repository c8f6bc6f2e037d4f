// Light patterns and polarization states of SESSION_FORMAT.md, their names on
// the wire and in file names. Thread-safety: reentrant.
#pragma once

#include <array>
#include <optional>
#include <string>
#include <vector>

#include "polarig/common/result.h"

namespace polarig {

using Vec3 = std::array<double, 3>;

enum class Polarization { Cross, Parallel };

std::string toString(Polarization p);
std::optional<Polarization> parsePolarization(const std::string& s);

struct Pattern {
  enum class Kind { Dark, Full, Gradient, Point };
  Kind kind = Kind::Dark;
  int axis = 0;   // Gradient: 0 = x, 1 = y, 2 = z
  int sign = 1;   // Gradient: +1 for "x+", -1 for the complement "x-"
  int led = 0;    // Point: LED index

  static Pattern dark() { return {}; }
  static Pattern full() { return {Kind::Full, 0, 1, 0}; }
  static Pattern gradient(int axis, int sign) { return {Kind::Gradient, axis, sign, 0}; }
  static Pattern point(int led) { return {Kind::Point, 0, 1, led}; }

  // Wire name: "dark", "full", "x+", "z-", "point:12".
  std::string name() const;
  // File-name token: "dark", "full", "xp", "zm", "point12".
  std::string fileToken() const;
  // Intensity in [0, 1] of the LED at unit direction w (rig frame).
  double intensity(const Vec3& w, int led_index) const;
  // Per-LED intensities for a rig's LED directions.
  std::vector<float> intensities(const std::vector<Vec3>& leds) const;

  bool operator==(const Pattern& o) const {
    return kind == o.kind && axis == o.axis && sign == o.sign && led == o.led;
  }
  bool operator!=(const Pattern& o) const { return !(*this == o); }
};

// Parses a wire name; `led_count` bounds point:N. Errors name the text.
Result<Pattern> parsePattern(const std::string& s, int led_count);

// One shot of a capture protocol.
struct ShotSpec {
  Pattern pattern;
  Polarization polarization = Polarization::Cross;
  // "00_dark_cross": the stem of this shot's frame files, index two digits.
  std::string fileStem(int index) const;
};

// The calibration target a protocol's shots show (SESSION_FORMAT.md 1.1,
// take.json "board"): a ChArUco board, its sizes in metres, the ArUco
// dictionary by OpenCV's name (e.g. "DICT_5X5_100").
struct BoardSpec {
  std::string type = "charuco";
  int squares_x = 0, squares_y = 0;
  double square_m = 0, marker_m = 0;
  std::string dictionary;
};

struct CaptureProtocol {
  std::string name;
  std::string description;
  std::vector<ShotSpec> shots;
  std::optional<BoardSpec> board;  // calibration protocols: one board pose per shot
};

}  // namespace polarig
