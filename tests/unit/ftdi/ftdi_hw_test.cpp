// Real-hardware checks of the FTDI trigger. Exit 77 (CTest skip) with a
// one-line reason when the hardware is not there.
//   polarig_ftdi_hw_probe: needs an FTDI-class device (vendor 0x0403).
//   polarig_ftdi_hw_pulse: needs POLARIG_FTDI_TEST_SERIAL naming a device
//     whose pin (POLARIG_FTDI_TEST_LINE, default 0) is safe to pulse. Besides
//     firing, it checks the bit-bang rate: long pulses written back to back
//     must take about their summed width once the chip's FIFO is full; the
//     apparent rate factor is printed either way.
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <string>

#include "polarig/drivers/ftdi/backends.h"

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

bool usbBus() {
  std::error_code ec;
  return std::filesystem::exists("/dev/bus/usb", ec);
}

int probe() {
  if (!usbBus()) return skip("no USB bus on this machine (/dev/bus/usb is missing)");
  const nlohmann::json j = probeFtdi();
  std::printf("%s\n", j.dump(2).c_str());
  if (!j.empty() && j[0].contains("error")) return fail(j[0]["error"].get<std::string>());
  if (j.empty()) return skip("no FTDI device (vendor 0x0403) on the USB bus");
  for (const auto& d : j)
    if (d["vid"] != "0x0403") return fail("probe listed a non-FTDI device: " + d.dump());
  return 0;
}

int pulse() {
  if (!usbBus()) return skip("no USB bus on this machine (/dev/bus/usb is missing)");
  const char* serial = std::getenv("POLARIG_FTDI_TEST_SERIAL");
  if (serial == nullptr)
    return skip("set POLARIG_FTDI_TEST_SERIAL to an FTDI device whose pin is safe to pulse");
  const char* line = std::getenv("POLARIG_FTDI_TEST_LINE");
  const char* pid = std::getenv("POLARIG_FTDI_TEST_PID");
  BackendRegistry reg;
  registerFtdiBackends(reg);
  auto make = [&](double width_us) {
    DeviceConfig c;
    c.id = "hw_ftdi";
    c.kind = DeviceKind::Trigger;
    c.backend = "ftdi";
    c.where = "env";
    c.params = {{"serial", serial},
                {"line", line != nullptr ? std::atoi(line) : 0},
                {"pid", pid != nullptr ? pid : "0x6014"},
                {"pulse_width_us", width_us},
                {"usb_timeout_ms", 2000}};
    return reg.makeTrigger(c);
  };
  {
    auto b = make(100);
    if (!b) return fail(b.error().message);
    TriggerOutput dev("hw_ftdi", "ftdi", DeviceTiming{}, std::move(b).value());
    if (Status st = dev.open(); !st) return fail(st.error().message);
    for (int i = 0; i < 20; ++i)
      if (auto t = dev.fire(); !t) return fail(t.error().message);
    std::printf("%s\n", dev.describe().dump(2).c_str());
    dev.close();
  }
  // Rate check: 12 pulses of 40 ms; the FIFO (1 KiB on an FT232H) holds about
  // two, so the writes block for the rest.
  constexpr int kPulses = 12;
  constexpr double kWidthMs = 40;
  auto b = make(kWidthMs * 1e3);
  if (!b) return fail(b.error().message);
  TriggerOutput dev("hw_ftdi", "ftdi", DeviceTiming{}, std::move(b).value());
  if (Status st = dev.open(); !st) return fail(st.error().message);
  const double width_ms = dev.describe()["info"]["bitbang"]["width_us"].get<double>() / 1e3;
  const TimeNs t0 = SteadyClock::instance().now();
  for (int i = 0; i < kPulses; ++i)
    if (auto t = dev.fire(); !t) return fail(t.error().message);
  const double elapsed_ms = nsToMs(SteadyClock::instance().now() - t0);
  dev.close();
  const double lo = (kPulses - 3) * width_ms, hi = kPulses * width_ms + 100;
  const double apparent = 16.0 * ((kPulses - 2) * width_ms) / std::max(elapsed_ms, 1e-3);
  std::printf(
      "%d pulses of %.3f ms took %.1f ms (expected %.0f..%.0f); apparent bitbang_rate_factor about "
      "%.1f\n",
      kPulses, width_ms, elapsed_ms, lo, hi, apparent);
  if (elapsed_ms < lo || elapsed_ms > hi)
    return fail(
        "the bit-bang clock does not run at the planned rate; set params.bitbang_rate_factor (see "
        "ftdi.md)");
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  const std::string mode = argc > 1 ? argv[1] : "";
  if (mode == "probe") return probe();
  if (mode == "pulse") return pulse();
  return fail("usage: polarig_ftdi_hw_test probe|pulse");
}
