#include "plan.h"

#include <map>
#include <optional>
#include <tuple>

#include <Eigen/Dense>

namespace polarig::reconstruction::detail {
namespace {

constexpr char kAxisName[] = {'x', 'y', 'z'};

using Key = std::tuple<int, int, int, int, int>;  // kind, axis, sign, led, polarization

Key keyOf(const Pattern& p, Polarization pol) {
  const int axis = p.kind == Pattern::Kind::Gradient ? p.axis : 0;
  const int sign = p.kind == Pattern::Kind::Gradient ? p.sign : 0;
  const int led = p.kind == Pattern::Kind::Point ? p.led : 0;
  return {static_cast<int>(p.kind), axis, sign, led, pol == Polarization::Cross ? 0 : 1};
}

// Builds the linear combinations; buffers are allocated on first use.
class Builder {
 public:
  explicit Builder(const std::vector<ShotFrame>& shots) {
    // A later shot of the same pattern and state replaces an earlier one
    // (the manifest already drops superseded shots; this keeps one of each).
    for (std::size_t i = 0; i < shots.size(); ++i)
      index_[keyOf(shots[i].pattern, shots[i].polarization)] = static_cast<int>(i);
  }

  std::optional<int> find(const Pattern& p, Polarization pol) const {
    auto it = index_.find(keyOf(p, pol));
    if (it == index_.end()) return std::nullopt;
    return it->second;
  }

  int buf(int shot) {
    used_[shot] = true;
    auto it = buf_of_.find(shot);
    if (it != buf_of_.end()) return it->second;
    const int b = static_cast<int>(bufs_.size());
    bufs_.push_back(shot);
    buf_of_[shot] = b;
    return b;
  }

  // Adds c * shot to `lin`, merging terms of the same buffer.
  void add(Lin& lin, int shot, float c) {
    const int b = buf(shot);
    for (Term& t : lin)
      if (t.buf == b) {
        t.c += c;
        return;
      }
    lin.push_back({b, c});
  }

  void scale(Lin& lin, float s) {
    for (Term& t : lin) t.c *= s;
  }

  std::vector<int> takeBufs() { return bufs_; }
  bool used(int shot) const { return used_.count(shot) != 0; }

 private:
  std::map<Key, int> index_;
  std::map<int, int> buf_of_;
  std::map<int, bool> used_;
  std::vector<int> bufs_;
};

std::string shotName(const ShotFrame& s) {
  return "shot " + std::to_string(s.index) + " (" + s.pattern.name() + "/" + toString(s.polarization) + ")";
}

}  // namespace

Result<Plan> makePlan(const std::vector<ShotFrame>& shots, const std::vector<Vec3>& leds) {
  Plan plan;
  Builder b(shots);
  const Polarization kC = Polarization::Cross, kP = Polarization::Parallel;
  if (auto d = b.find(Pattern::dark(), kC)) plan.dark = *d;
  else if (auto dp = b.find(Pattern::dark(), kP)) plan.dark = *dp;

  const auto full_c = b.find(Pattern::full(), kC);
  const auto full_p = b.find(Pattern::full(), kP);
  auto grad = [&](int a, int s, Polarization pol) { return b.find(Pattern::gradient(a, s), pol); };

  // Full-on cross: the full shot and every complement pair's sum are each an
  // estimate of it (x+ + x- = full); their mean has less noise than one.
  int n_full = 0;
  if (full_c) {
    b.add(plan.full_cross, *full_c, 1.0f);
    ++n_full;
  }
  for (int a = 0; a < 3; ++a)
    if (auto p = grad(a, 1, kC), m = grad(a, -1, kC); p && m) {
      b.add(plan.full_cross, *p, 1.0f);
      b.add(plan.full_cross, *m, 1.0f);
      ++n_full;
    }
  if (n_full > 0) b.scale(plan.full_cross, 1.0f / static_cast<float>(n_full));

  // Diffuse normals from gradients: n ∝ L_a+ - L_a- with complements, else
  // n ∝ 2 L_a - L_full (both equal (1/3) rho n_a for a Lambertian surface).
  std::string diffuse_missing;
  std::array<std::string, 3> axis_method;
  if (n_full > 0) {
    for (int a = 0; a < 3 && diffuse_missing.empty(); ++a) {
      Lin& num = plan.diffuse_num[static_cast<std::size_t>(a)];
      const auto p = grad(a, 1, kC), m = grad(a, -1, kC);
      if (p && m) {
        b.add(num, *p, 1.0f);
        b.add(num, *m, -1.0f);
        axis_method[static_cast<std::size_t>(a)] = "complement difference";
      } else if (p && full_c) {
        b.add(num, *p, 2.0f);
        b.add(num, *full_c, -1.0f);
        axis_method[static_cast<std::size_t>(a)] = "2 L_a+ - L_full";
      } else if (m && full_c) {
        b.add(num, *full_c, 1.0f);
        b.add(num, *m, -2.0f);
        axis_method[static_cast<std::size_t>(a)] = "L_full - 2 L_a-";
      } else {
        diffuse_missing = std::string("protocol has no ") + kAxisName[a] + " gradient under cross (" +
                          kAxisName[a] + "+ and " + kAxisName[a] + "-, or one of them with full)";
      }
    }
  } else {
    diffuse_missing = "protocol has no full-on or complement pair under cross";
  }
  if (diffuse_missing.empty()) {
    plan.diffuse = DiffuseMethod::Gradient;
    plan.methods["normal_diffuse"] = {{"method", "spherical gradients, cross"},
                                      {"x", axis_method[0]}, {"y", axis_method[1]}, {"z", axis_method[2]}};
  } else {
    for (auto& l : plan.diffuse_num) l.clear();
    // Point lights under cross: least-squares photometric stereo.
    std::vector<int> points;
    for (std::size_t i = 0; i < shots.size(); ++i) {
      const ShotFrame& s = shots[i];
      if (s.pattern.kind != Pattern::Kind::Point || s.polarization != kC) continue;
      if (b.find(s.pattern, kC) != static_cast<int>(i)) continue;  // replaced by a later one
      points.push_back(static_cast<int>(i));
    }
    if (points.size() >= 3) {
      Eigen::MatrixXd S(static_cast<Eigen::Index>(points.size()), 3);
      nlohmann::json used_leds = nlohmann::json::array();
      for (std::size_t k = 0; k < points.size(); ++k) {
        const int led = shots[static_cast<std::size_t>(points[k])].pattern.led;
        if (led < 0 || static_cast<std::size_t>(led) >= leds.size())
          return paramError("leds", "bad_led",
                            shotName(shots[static_cast<std::size_t>(points[k])]) + ": LED " +
                                std::to_string(led) + " is not in take.json leds (" +
                                std::to_string(leds.size()) + " LEDs)");
        const Vec3& w = leds[static_cast<std::size_t>(led)];
        Eigen::Vector3d v(w[0], w[1], w[2]);
        if (v.norm() <= 0)
          return paramError("leds", "bad_led", "take.json leds[" + std::to_string(led) + "] is not a direction");
        S.row(static_cast<Eigen::Index>(k)) = v.normalized().transpose();
        used_leds.push_back(led);
      }
      const Eigen::JacobiSVD<Eigen::MatrixXd> svd(S);
      const double cond = svd.singularValues()(0) / std::max(1e-12, svd.singularValues()(2));
      if (cond > 1e3)
        return paramError("protocol", "degenerate_lights",
                          "point lights " + used_leds.dump() +
                              " are (nearly) coplanar with the origin: cannot make diffuse normals");
      const Eigen::MatrixXd M = (S.transpose() * S).inverse() * S.transpose();  // g = M I
      for (std::size_t k = 0; k < points.size(); ++k) {
        const int shot = points[k];
        for (int a = 0; a < 3; ++a)
          b.add(plan.diffuse_num[static_cast<std::size_t>(a)], shot,
                static_cast<float>(M(a, static_cast<Eigen::Index>(k))));
        plan.point_bufs.push_back(b.buf(shot));
      }
      plan.diffuse = DiffuseMethod::Points;
      plan.methods["normal_diffuse"] = {{"method", points.size() == 3 ? "photometric stereo, 3 point lights"
                                                                      : "least-squares photometric stereo"},
                                        {"leds", used_leds}, {"condition", cond}};
    } else if (!points.empty()) {
      diffuse_missing += "; and only " + std::to_string(points.size()) + " point light(s) under cross (3 needed)";
    }
  }

  // Specular: S = parallel - cross per pattern; r ∝ S_a+ - S_a- or 2 S_a - S_full.
  std::string specular_missing;
  const bool have_parallel = [&] {
    for (const auto& s : shots)
      if (s.polarization == kP && s.pattern.kind != Pattern::Kind::Dark) return true;
    return false;
  }();
  if (!have_parallel) specular_missing = "no parallel shots";
  int n_sfull = 0;
  if (specular_missing.empty()) {
    if (full_c && full_p) {
      b.add(plan.specular_full, *full_p, 1.0f);
      b.add(plan.specular_full, *full_c, -1.0f);
      ++n_sfull;
    }
    for (int a = 0; a < 3; ++a) {
      const auto pc = grad(a, 1, kC), mc = grad(a, -1, kC), pp = grad(a, 1, kP), mp = grad(a, -1, kP);
      if (pc && mc && pp && mp) {
        for (auto [shot, c] : {std::pair{*pp, 1.0f}, {*mp, 1.0f}, {*pc, -1.0f}, {*mc, -1.0f}})
          b.add(plan.specular_full, shot, c);
        ++n_sfull;
      }
    }
    if (n_sfull == 0) specular_missing = "no full-on or complement pair under both cross and parallel";
    else b.scale(plan.specular_full, 1.0f / static_cast<float>(n_sfull));
  }
  std::array<std::string, 3> spec_method;
  const bool sfull_shots = full_c && full_p;
  for (int a = 0; a < 3 && specular_missing.empty(); ++a) {
    Lin& num = plan.specular_num[static_cast<std::size_t>(a)];
    const auto pc = grad(a, 1, kC), mc = grad(a, -1, kC), pp = grad(a, 1, kP), mp = grad(a, -1, kP);
    if (pc && mc && pp && mp) {
      for (auto [shot, c] : {std::pair{*pp, 1.0f}, {*mp, -1.0f}, {*pc, -1.0f}, {*mc, 1.0f}}) b.add(num, shot, c);
      spec_method[static_cast<std::size_t>(a)] = "complement difference";
    } else if (pc && pp && sfull_shots) {
      for (auto [shot, c] : {std::pair{*pp, 2.0f}, {*pc, -2.0f}, {*full_p, -1.0f}, {*full_c, 1.0f}})
        b.add(num, shot, c);
      spec_method[static_cast<std::size_t>(a)] = "2 S_a+ - S_full";
    } else if (mc && mp && sfull_shots) {
      for (auto [shot, c] : {std::pair{*full_p, 1.0f}, {*full_c, -1.0f}, {*mp, -2.0f}, {*mc, 2.0f}})
        b.add(num, shot, c);
      spec_method[static_cast<std::size_t>(a)] = "S_full - 2 S_a-";
    } else {
      specular_missing = std::string("no ") + kAxisName[a] + " gradient under both cross and parallel";
    }
  }
  if (specular_missing.empty()) {
    plan.specular = true;
    plan.methods["normal_specular"] = {{"method", "polarized spherical gradients, parallel - cross, half vector"},
                                       {"x", spec_method[0]}, {"y", spec_method[1]}, {"z", spec_method[2]}};
  } else {
    for (auto& l : plan.specular_num) l.clear();
    plan.specular_full.clear();
    plan.skipped["normal_specular"] = specular_missing + ": cannot make specular normals";
    plan.skipped["albedo_specular"] = specular_missing + ": cannot make specular albedo";
  }

  if (plan.diffuse == DiffuseMethod::None) {
    const std::string msg = diffuse_missing + ": cannot make diffuse normals";
    if (!plan.specular) return paramError("protocol", "no_maps", msg);
    plan.skipped["normal_diffuse"] = msg;
  }
  if (plan.diffuse == DiffuseMethod::None || plan.full_cross.empty()) {
    if (plan.diffuse != DiffuseMethod::Points)
      plan.skipped["albedo_diffuse"] = "no full-on equivalent under cross: cannot make diffuse albedo";
  }

  // Motion: every complement pair with its full shot, under either state.
  for (Polarization pol : {kC, kP}) {
    const auto f = b.find(Pattern::full(), pol);
    if (!f) continue;
    for (int a = 0; a < 3; ++a)
      if (auto p = grad(a, 1, pol), m = grad(a, -1, pol); p && m) plan.motion.push_back({a, pol, *p, *m, *f});
  }

  plan.bufs = b.takeBufs();  // the dark frame is read as the dark row, not a buffer
  for (std::size_t i = 0; i < shots.size(); ++i)
    if (static_cast<int>(i) != plan.dark && !b.used(static_cast<int>(i))) plan.unused.push_back(shotName(shots[i]));
  return plan;
}

}  // namespace polarig::reconstruction::detail
