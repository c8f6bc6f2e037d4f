// Fast deterministic random numbers for rendering noise: splitmix64 to seed,
// xoshiro256+ for bulk bits, and a table of standard normal samples indexed by
// 16 random bits (one 64-bit draw gives four pixels' noise).
// Thread-safety: thread-bound (each camera thread owns its generator).
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

namespace polarig::sim {

inline std::uint64_t splitmix64(std::uint64_t& state) {
  std::uint64_t z = (state += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

// Uniform in [0, 1) from a splitmix stream (for procedural set-up).
inline double uniform01(std::uint64_t& state) {
  return static_cast<double>(splitmix64(state) >> 11) * 0x1.0p-53;
}

class Xoshiro256 {
 public:
  explicit Xoshiro256(std::uint64_t seed) {
    for (auto& w : s_) w = splitmix64(seed);
  }
  std::uint64_t next() {
    const std::uint64_t result = s_[0] + s_[3];
    const std::uint64_t t = s_[1] << 17;
    s_[2] ^= s_[0];
    s_[3] ^= s_[1];
    s_[1] ^= s_[2];
    s_[0] ^= s_[3];
    s_[2] ^= t;
    s_[3] = (s_[3] << 45) | (s_[3] >> 19);
    return result;
  }

 private:
  std::array<std::uint64_t, 4> s_{};
};

// 65536 standard normal samples (Box-Muller), shared and immutable.
inline const std::vector<float>& normalTable() {
  static const std::vector<float> table = [] {
    std::vector<float> t(65536);
    std::uint64_t s = 0x5EEDull;
    for (std::size_t i = 0; i < t.size(); i += 2) {
      const double u1 = 1.0 - uniform01(s);  // (0, 1]
      const double u2 = uniform01(s);
      const double r = std::sqrt(-2.0 * std::log(u1));
      t[i] = static_cast<float>(r * std::cos(2 * M_PI * u2));
      t[i + 1] = static_cast<float>(r * std::sin(2 * M_PI * u2));
    }
    return t;
  }();
  return table;
}

}  // namespace polarig::sim
