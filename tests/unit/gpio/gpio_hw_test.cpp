// Real-hardware checks of the GPIO back ends. Exit 77 (CTest skip) with a
// one-line reason when the hardware is not there.
//   polarig_gpio_hw_probe: needs /dev/gpiochip*; lists chips through libgpiod.
//   polarig_gpio_hw_pulse: needs POLARIG_GPIO_TEST_CHIP and _LINE naming a
//     line that is safe to pulse; with POLARIG_GPIO_TEST_LOOPBACK_LINE (an
//     input wired to it) it also checks the pulse comes back as an edge.
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <string>

#include "polarig/drivers/gpio/backends.h"

using namespace polarig;
using namespace polarig::drivers;

namespace {

int skip(const std::string& why) {
  std::printf("SKIP: %s\n", why.c_str());
  return 77;
}
int fail(const std::string& why) {
  std::fprintf(stderr, "FAIL: %s\n", why.c_str());
  return 1;
}

bool anyChip() {
  std::error_code ec;
  for (const auto& e : std::filesystem::directory_iterator("/dev", ec))
    if (e.path().filename().string().rfind("gpiochip", 0) == 0) return true;
  return false;
}

int probe() {
  if (!anyChip()) return skip("no /dev/gpiochip* on this machine");
  const nlohmann::json j = probeGpio();
  std::printf("%s\n", j.dump(2).c_str());
  if (!j.is_array() || j.empty()) return fail("chips exist in /dev but probeGpio() listed none");
  for (const auto& c : j) {
    if (c.contains("error")) return fail(c["error"].get<std::string>());
    if (c["num_lines"].get<unsigned>() != c["lines"].size())
      return fail("line count mismatch on " + c["name"].get<std::string>());
  }
  return 0;
}

int pulse() {
  if (!anyChip()) return skip("no /dev/gpiochip* on this machine");
  const char* chip = std::getenv("POLARIG_GPIO_TEST_CHIP");
  const char* line = std::getenv("POLARIG_GPIO_TEST_LINE");
  if (chip == nullptr || line == nullptr)
    return skip(
        "set POLARIG_GPIO_TEST_CHIP and POLARIG_GPIO_TEST_LINE to a line that is safe to pulse");
  DeviceConfig c;
  c.id = "hw_trigger";
  c.kind = DeviceKind::Trigger;
  c.backend = "gpio";
  c.where = "env";
  c.params = {{"chip", chip}, {"line", std::atoi(line)}, {"pulse_width_us", 100}};
  const char* loop = std::getenv("POLARIG_GPIO_TEST_LOOPBACK_LINE");
  if (loop != nullptr)
    c.params["exposure_inputs"] = {{{"name", "loopback"}, {"line", std::atoi(loop)}}};
  BackendRegistry reg;
  registerGpioBackends(reg);
  auto b = reg.makeTrigger(c);
  if (!b) return fail(b.error().message);
  TriggerOutput dev("hw_trigger", "gpio", DeviceTiming{}, std::move(b).value());
  if (Status st = dev.open(); !st) return fail(st.error().message);
  for (int i = 0; i < 20; ++i) {
    auto t = dev.fire();
    if (!t) return fail(t.error().message);
    if (loop != nullptr) {
      auto edges = dev.exposureEdges(t.value(), t.value() + 50 * kMillisecond);
      if (!edges) return fail(edges.error().message);
      if (edges->size() != 1)
        return fail("pulse " + std::to_string(i) + " not seen on the loopback line");
      const TimeNs lag = (*edges)[0].rising_ns - t.value();
      std::printf("pulse %d: edge %+lld ns from fire()\n", i, static_cast<long long>(lag));
      if (lag < -50 * kMicrosecond || lag > 5 * kMillisecond)
        return fail("edge time far from fire() time");
    }
  }
  std::printf("%s\n", dev.describe().dump(2).c_str());
  dev.close();
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  const std::string mode = argc > 1 ? argv[1] : "";
  if (mode == "probe") return probe();
  if (mode == "pulse") return pulse();
  return fail("usage: polarig_gpio_hw_test probe|pulse");
}
