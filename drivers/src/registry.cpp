#include "polarig/drivers/registry.h"

#include <set>

namespace polarig::drivers {

Status checkKnownKeys(const nlohmann::json& obj, const std::string& where, std::initializer_list<const char*> known,
                      const std::string& what) {
  if (!obj.is_object()) return {};
  for (const auto& [key, value] : obj.items()) {
    bool ok = false;
    for (const char* k : known) ok = ok || key == k;
    if (!ok) {
      std::string list;
      for (const char* k : known) list += (list.empty() ? "" : ", ") + std::string(k);
      return paramError(where + "." + key, "unknown_field",
                        where + "." + key + ": unknown parameter" + what + " (known: " + list + ")");
    }
  }
  return {};
}

Status checkKnownParams(const DeviceConfig& c, std::initializer_list<const char*> known) {
  if (!c.params.is_object())
    return paramError(c.where + ".params", "bad_type", c.where + ": params must be an object");
  return checkKnownKeys(c.params, c.where + ".params", known, " for backend \"" + c.backend + "\"");
}

std::vector<std::string> BackendRegistry::names(DeviceKind kind) const {
  std::vector<std::string> out;
  auto collect = [&](const auto& m) {
    for (const auto& [name, f] : m) out.push_back(name);
  };
  switch (kind) {
    case DeviceKind::Camera: collect(cameras_); break;
    case DeviceKind::Light: collect(lights_); break;
    case DeviceKind::Polarizer: collect(polarizers_); break;
    case DeviceKind::Trigger: collect(triggers_); break;
  }
  return out;
}

Result<std::unique_ptr<Rig>> Rig::build(const std::vector<DeviceConfig>& devices,
                                        const std::vector<Vec3>& leds,
                                        const BackendRegistry& registry) {
  auto rig = std::make_unique<Rig>();
  rig->leds_ = leds;
  std::set<std::string> ids;
  for (const DeviceConfig& c : devices) {
    if (!ids.insert(c.id).second)
      return paramError(c.where + ".id", "duplicate_id", c.where + ": device id \"" + c.id + "\" is used twice");
    auto single = [&](bool taken) -> Status {
      if (taken)
        return paramError(c.where + ".kind", "duplicate_role",
                          c.where + ": the rig has one " + toString(c.kind) + " already");
      return {};
    };
    switch (c.kind) {
      case DeviceKind::Camera: {
        auto b = registry.makeCamera(c);
        if (!b) return std::move(b).error();
        rig->cameras_.push_back(std::make_unique<Camera>(c.id, c.backend, c.timing,
                                                         std::move(b).value(), c.pool_frames));
        break;
      }
      case DeviceKind::Light: {
        if (auto st = single(rig->light_ != nullptr); !st) return std::move(st).error();
        auto b = registry.makeLight(c);
        if (!b) return std::move(b).error();
        rig->light_ = std::make_unique<Light>(c.id, c.backend, c.timing, std::move(b).value(), leds);
        break;
      }
      case DeviceKind::Polarizer: {
        if (auto st = single(rig->polarizer_ != nullptr); !st) return std::move(st).error();
        auto b = registry.makePolarizer(c);
        if (!b) return std::move(b).error();
        rig->polarizer_ = std::make_unique<Polarizer>(c.id, c.backend, c.timing, std::move(b).value());
        break;
      }
      case DeviceKind::Trigger: {
        if (auto st = single(rig->trigger_ != nullptr); !st) return std::move(st).error();
        auto b = registry.makeTrigger(c);
        if (!b) return std::move(b).error();
        rig->trigger_ = std::make_unique<TriggerOutput>(c.id, c.backend, c.timing, std::move(b).value());
        break;
      }
    }
  }
  auto need = [](bool have, const char* what) -> Status {
    if (!have)
      return paramError("devices", "missing_device", std::string("the rig config has no ") + what);
    return {};
  };
  if (auto st = need(!rig->cameras_.empty(), "camera"); !st) return std::move(st).error();
  if (auto st = need(rig->light_ != nullptr, "light controller"); !st) return std::move(st).error();
  if (auto st = need(rig->polarizer_ != nullptr, "polarizer"); !st) return std::move(st).error();
  if (auto st = need(rig->trigger_ != nullptr, "trigger output"); !st) return std::move(st).error();
  return rig;
}

Status Rig::openAll() {
  for (Device* d : all())
    if (auto st = d->open(); !st) return st;
  return {};
}

void Rig::closeAll() {
  for (Device* d : all()) d->close();
}

std::vector<Camera*> Rig::cameras() const {
  std::vector<Camera*> out;
  for (const auto& c : cameras_) out.push_back(c.get());
  return out;
}

Device* Rig::find(const std::string& id) const {
  for (Device* d : all())
    if (d->id() == id) return d;
  return nullptr;
}

std::vector<Device*> Rig::all() const {
  std::vector<Device*> out;
  for (const auto& c : cameras_) out.push_back(c.get());
  if (light_) out.push_back(light_.get());
  if (polarizer_) out.push_back(polarizer_.get());
  if (trigger_) out.push_back(trigger_.get());
  return out;
}

bool Rig::allSimulated() const {
  for (Device* d : all())
    if (!d->isSimulated()) return false;
  return true;
}

}  // namespace polarig::drivers
