// Trigger "ftdi" against the mocked libusb seam: the set-up sequence, the
// pulse on the pin as the chip model decodes it, and every error path.
#include <gtest/gtest.h>

#include <algorithm>
#include <filesystem>

#include "mock_usb_bus.h"
#include "polarig/drivers/ftdi/backends.h"

namespace polarig::drivers::ftdi {
namespace {

using testing::MockUsbBus;

DeviceConfig ftdiConfig(nlohmann::json params) {
  DeviceConfig c;
  c.id = "trig";
  c.kind = DeviceKind::Trigger;
  c.backend = "ftdi";
  c.params = std::move(params);
  c.where = "rig.json: devices[3]";
  return c;
}

nlohmann::json baseParams() {
  return {{"vid", "0x0403"},
          {"pid", "0x6014"},
          {"interface", "A"},
          {"line", 0},
          {"pulse_width_us", 100}};
}

class FtdiTrigger : public ::testing::Test {
 protected:
  void SetUp() override { bus->addDevice(0x0403, 0x6014, "FT1ABCDE"); }
  std::unique_ptr<TriggerBackend> make(nlohmann::json params) {
    auto r = makeFtdiTrigger(ftdiConfig(std::move(params)), bus);
    EXPECT_TRUE(r.ok()) << (r.ok() ? "" : r.error().message);
    return r.ok() ? std::move(r).value() : nullptr;
  }
  std::shared_ptr<MockUsbBus> bus = std::make_shared<MockUsbBus>();
};

TEST_F(FtdiTrigger, OpenDetachesClaimsResetsAndEntersBitbang) {
  auto b = make(baseParams());
  ASSERT_TRUE(b->open().ok());
  EXPECT_EQ(bus->callsOf("detach").size(), 1u);
  ASSERT_EQ(bus->callsOf("claim").size(), 1u);
  EXPECT_EQ(bus->callsOf("claim")[0].index, 0);  // interface A = USB interface 0
  const auto ctl = bus->callsOf("control");
  ASSERT_EQ(ctl.size(), 3u);
  EXPECT_EQ(ctl[0].request, 0x00);  // SIO_RESET
  EXPECT_EQ(ctl[0].index, 1);
  EXPECT_EQ(ctl[1].request, 0x03);  // SIO_SET_BAUDRATE
  EXPECT_EQ(ctl[1].index & 0xFF, 1);
  EXPECT_EQ(ctl[2].request, 0x0B);  // SIO_SET_BITMODE
  EXPECT_EQ(bus->bitmode(), 0x01);
  EXPECT_EQ(bus->outputMask(), 0x01);
  // The pin is driven to idle at open.
  const auto bulk = bus->callsOf("bulk");
  ASSERT_EQ(bulk.size(), 1u);
  EXPECT_EQ(bulk[0].endpoint, 0x02);
  EXPECT_EQ(bulk[0].data, std::vector<std::uint8_t>{0x00});
}

TEST_F(FtdiTrigger, InterfaceBLine5) {
  auto p = baseParams();
  p["interface"] = "B";
  p["line"] = 5;
  auto b = make(p);
  ASSERT_TRUE(b->open().ok());
  EXPECT_EQ(bus->callsOf("claim")[0].index, 1);
  EXPECT_EQ(bus->callsOf("control")[0].index, 2);
  EXPECT_EQ(bus->callsOf("control")[1].index & 0xFF, 2);
  EXPECT_EQ(bus->outputMask(), 0x20);
  ASSERT_TRUE(b->fire().ok());
  const auto bulk = bus->callsOf("bulk");
  EXPECT_EQ(bulk.back().endpoint, 0x04);
  EXPECT_EQ(bulk.back().data.front(), 0x20);
  EXPECT_EQ(bulk.back().data.back(), 0x00);
}

TEST_F(FtdiTrigger, PulseWidthOnThePinMatchesConfig) {
  for (double width_us : {5.0, 20.0, 100.0, 333.0, 1000.0, 10'000.0, 40'000.0}) {
    SCOPED_TRACE(width_us);
    bus->clearCalls();
    auto p = baseParams();
    p["pulse_width_us"] = width_us;
    auto b = make(p);
    ASSERT_TRUE(b->open().ok());
    const TimeNs before = SteadyClock::instance().now();
    auto t = b->fire();
    ASSERT_TRUE(t.ok()) << t.error().message;
    const auto bulk = bus->callsOf("bulk");
    ASSERT_EQ(bulk.size(), 2u) << "one write at open (idle), one per pulse";
    const auto& bytes = bulk.back().data;
    EXPECT_LE(bytes.size(), 512u) << "a pulse fits one high-speed packet";
    EXPECT_EQ(bytes.back(), 0x00) << "ends at the idle level";
    // One contiguous active run, then idle.
    const auto first_idle = std::find(bytes.begin(), bytes.end(), 0x00);
    EXPECT_EQ(first_idle, bytes.end() - 1);
    const double w = bus->pulseWidthNs(bytes, 0, false, 16);
    EXPECT_NEAR(w, width_us * 1e3, width_us * 1e3 * 0.005 + 1.0);
    EXPECT_NEAR(b->info()["bitbang"]["width_us"].get<double>(), w / 1e3, 1e-6);
    // The returned time is the host time just before the write was submitted.
    EXPECT_GE(t.value(), before);
    EXPECT_LE(t.value(), bulk.back().t_begin);
    b->close();
  }
}

TEST_F(FtdiTrigger, ActiveLowInvertsTheBytes) {
  auto p = baseParams();
  p["active_low"] = true;
  p["line"] = 3;
  auto b = make(p);
  ASSERT_TRUE(b->open().ok());
  EXPECT_EQ(bus->callsOf("bulk")[0].data, std::vector<std::uint8_t>{0x08});  // idle high
  ASSERT_TRUE(b->fire().ok());
  const std::vector<std::uint8_t> bytes = bus->callsOf("bulk").back().data;
  EXPECT_EQ(bytes.front(), 0x00);
  EXPECT_EQ(bytes.back(), 0x08);
  EXPECT_NEAR(bus->pulseWidthNs(bytes, 3, true, 16), 100e3, 500);
}

TEST(FtdiBitbangPlan, ArithmeticAndLimits) {
  // 100 us at the default 1 MB/s cap: divisor 192 -> 12 MHz / 192 = 62.5 kBd,
  // x16 = 1 MB/s, 1 us per byte, 100 bytes.
  auto p = planBitbang(100e3, 1, 16, 1e6, "f");
  ASSERT_TRUE(p.ok());
  EXPECT_EQ(p->divisor, 192u);
  EXPECT_EQ(p->value, 192);
  EXPECT_EQ(p->index, 0x0201);
  EXPECT_DOUBLE_EQ(p->byte_period_ns, 1000.0);
  EXPECT_EQ(p->high_bytes, 100u);
  // A different rate factor changes the divisor, not the width.
  auto q = planBitbang(100e3, 1, 4, 1e6, "f");
  ASSERT_TRUE(q.ok());
  EXPECT_EQ(q->divisor, 48u);
  EXPECT_NEAR(q->width_ns, 100e3, 1);
  // Too long for one write: 511 bytes at divisor 16383 is about 43.6 ms.
  auto tooLong = planBitbang(50e6, 1, 16, 1e6, "rig.json: devices[3].params.pulse_width_us");
  ASSERT_FALSE(tooLong.ok());
  EXPECT_EQ(tooLong.error().field, "rig.json: devices[3].params.pulse_width_us");
  // 1.5 us at 1 byte/us cannot be made within 5 %; a faster cap can.
  EXPECT_FALSE(planBitbang(1.5e3, 1, 16, 1e6, "f").ok());
  auto fast = planBitbang(1.5e3, 1, 16, 1e7, "f");
  ASSERT_TRUE(fast.ok());
  EXPECT_NEAR(fast->width_ns, 1.5e3, 1.5e3 * 0.05);
}

TEST_F(FtdiTrigger, NoDeviceListsWhatIsThere) {
  auto b2 = std::make_shared<MockUsbBus>();
  b2->addDevice(0x0403, 0x6010, "FT2232X");
  auto r = makeFtdiTrigger(ftdiConfig(baseParams()), b2);
  ASSERT_TRUE(r.ok());
  Status st = r.value()->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "no_device");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.pid");
  EXPECT_NE(st.error().message.find("0403:6014"), std::string::npos) << st.error().message;
  EXPECT_NE(st.error().message.find("0403:6010"), std::string::npos) << st.error().message;
  EXPECT_NE(st.error().message.find("FT2232X"), std::string::npos) << st.error().message;
}

TEST_F(FtdiTrigger, WrongVidIsNoDevice) {
  auto p = baseParams();
  p["vid"] = "0x1234";
  auto b = make(p);
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "no_device");
  EXPECT_NE(st.error().message.find("1234:6014"), std::string::npos) << st.error().message;
}

TEST_F(FtdiTrigger, WrongSerialNamesTheSerialField) {
  auto p = baseParams();
  p["serial"] = "NOPE";
  auto b = make(p);
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "no_device");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.serial");
  EXPECT_NE(st.error().message.find("FT1ABCDE"), std::string::npos) << st.error().message;
}

TEST_F(FtdiTrigger, TwoMatchesWithoutSerialIsAmbiguous) {
  bus->addDevice(0x0403, 0x6014, "FT9ZZZ", 1, 7);
  auto b = make(baseParams());
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "ambiguous_device");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.serial");
  auto p = baseParams();
  p["serial"] = "FT9ZZZ";
  auto b2 = make(p);
  ASSERT_TRUE(b2->open().ok());
  EXPECT_EQ(b2->info()["address"], 7);
}

TEST_F(FtdiTrigger, NonHClassChipIsRefused) {
  auto b2 = std::make_shared<MockUsbBus>();
  b2->addDevice(0x0403, 0x6001, "FTR", 1, 4, 0x0600);  // an FT232R: 3 MHz clock
  auto p = baseParams();
  p["pid"] = "0x6001";
  auto r = makeFtdiTrigger(ftdiConfig(p), b2);
  ASSERT_TRUE(r.ok());
  Status st = r.value()->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "unsupported_chip");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.pid");
  EXPECT_EQ(b2->openHandles(), 0);
}

TEST_F(FtdiTrigger, PermissionDeniedSaysUdev) {
  bus->open_error = LIBUSB_ERROR_ACCESS;
  auto b = make(baseParams());
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "permission_denied");
  EXPECT_NE(st.error().message.find("udev"), std::string::npos) << st.error().message;
}

TEST_F(FtdiTrigger, ClaimedInterfaceIsNamed) {
  bus->claim_error = LIBUSB_ERROR_BUSY;
  auto b = make(baseParams());
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "interface_busy");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.interface");
  EXPECT_EQ(bus->openHandles(), 0) << "a failed open closes the handle";
}

TEST_F(FtdiTrigger, InitFailureClosesAndNamesTheStep) {
  bus->control_error[0x0B] = LIBUSB_ERROR_PIPE;
  auto b = make(baseParams());
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "usb_stall");
  EXPECT_NE(st.error().message.find("SIO_SET_BITMODE"), std::string::npos) << st.error().message;
  EXPECT_EQ(bus->openHandles(), 0);
}

TEST_F(FtdiTrigger, UsbTimeoutFaultsThenHeals) {
  TriggerOutput dev("trig", "ftdi", DeviceTiming{}, make(baseParams()));
  ASSERT_TRUE(dev.open().ok());
  bus->next_bulk_error = LIBUSB_ERROR_TIMEOUT;
  bus->next_bulk_sends = 0;
  auto r = dev.fire();
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().reason, "usb_timeout");
  EXPECT_NE(r.error().message.find("100 ms"), std::string::npos) << r.error().message;
  EXPECT_EQ(dev.state(), DeviceState::Fault);
  ASSERT_TRUE(dev.fire().ok());
  EXPECT_EQ(dev.state(), DeviceState::Ok);
  const auto d = dev.describe();
  EXPECT_EQ(d["counters"]["usb_timeouts"], 1);
  EXPECT_EQ(d["counters"]["pulses"], 1);
}

TEST_F(FtdiTrigger, ShortWriteIsAFault) {
  auto b = make(baseParams());
  ASSERT_TRUE(b->open().ok());
  bus->next_bulk_sends = 10;
  auto r = b->fire();
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().reason, "short_write");
  EXPECT_FALSE(b->disconnected());
}

TEST_F(FtdiTrigger, UnplugDisconnectsAndRecoverReFindsAndReInits) {
  TriggerOutput dev("trig", "ftdi", DeviceTiming{}, make(baseParams()));
  ASSERT_TRUE(dev.open().ok());
  bus->unplugAll();
  auto r = dev.fire();
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().reason, "disconnected");
  EXPECT_EQ(dev.state(), DeviceState::Disconnected);
  EXPECT_FALSE(dev.linkUp());
  Status rec = dev.recover();
  ASSERT_FALSE(rec.ok());
  EXPECT_EQ(rec.error().reason, "no_device");
  // Plugged back in: a new address, as after a real replug.
  bus->addDevice(0x0403, 0x6014, "FT1ABCDE", 1, 9);
  bus->kernel_driver_active = 1;
  bus->clearCalls();
  ASSERT_TRUE(dev.recover().ok());
  EXPECT_EQ(dev.state(), DeviceState::Ok);
  EXPECT_EQ(bus->callsOf("detach").size(), 1u);
  EXPECT_EQ(bus->callsOf("control").size(), 3u) << "reset, clock and bit-bang mode again";
  ASSERT_TRUE(dev.fire().ok());
  EXPECT_EQ(dev.describe()["info"]["address"], 9);
}

TEST_F(FtdiTrigger, CloseReleasesButStaysInBitbang) {
  auto b = make(baseParams());
  ASSERT_TRUE(b->open().ok());
  bus->clearCalls();
  b->close();
  EXPECT_EQ(bus->callsOf("release").size(), 1u);
  EXPECT_EQ(bus->callsOf("close").size(), 1u);
  EXPECT_TRUE(bus->callsOf("control").empty())
      << "no bit-mode reset: D0 would become TXD and idle high";
  EXPECT_TRUE(bus->callsOf("attach").empty());
  EXPECT_EQ(bus->openHandles(), 0);
}

TEST_F(FtdiTrigger, BadParamsNameTheField) {
  struct Case {
    nlohmann::json params;
    std::string field;
  };
  const std::vector<Case> cases = {
      {{{"vid", "xyz"}}, "rig.json: devices[3].params.vid"},
      {{{"pid", 70000}}, "rig.json: devices[3].params.pid"},
      {{{"line", 8}}, "rig.json: devices[3].params.line"},
      {{{"interface", "E"}}, "rig.json: devices[3].params.interface"},
      {{{"serial", 5}}, "rig.json: devices[3].params.serial"},
      {{{"pulse_width_us", 50000}}, "rig.json: devices[3].params.pulse_width_us"},
      {{{"usb_timeout_ms", 0}}, "rig.json: devices[3].params.usb_timeout_ms"},
      {{{"active_low", "yes"}}, "rig.json: devices[3].params.active_low"},
  };
  for (const Case& c : cases) {
    auto r = makeFtdiTrigger(ftdiConfig(c.params), bus);
    ASSERT_FALSE(r.ok()) << c.params.dump();
    EXPECT_EQ(r.error().code, ErrorCode::InvalidParams) << c.params.dump();
    EXPECT_EQ(r.error().field, c.field) << r.error().message;
  }
  // Decimal ids and defaults are accepted.
  EXPECT_TRUE(makeFtdiTrigger(ftdiConfig({{"vid", 1027}, {"pid", "24596"}}), bus).ok());
  EXPECT_TRUE(makeFtdiTrigger(ftdiConfig(nlohmann::json::object()), bus).ok());
}

TEST_F(FtdiTrigger, ProbeListsFtdiDevices) {
  bus->addDevice(0x0403, 0x6010, "FT2232X", 2, 3);
  bus->addDevice(0x1d6b, 0x0002, "", 1, 1);  // a hub: not FTDI
  const auto j = probeFtdi(*bus);
  ASSERT_EQ(j.size(), 2u);
  EXPECT_EQ(j[0]["vid"], "0x0403");
  EXPECT_EQ(j[0]["pid"], "0x6014");
  EXPECT_EQ(j[0]["serial"], "FT1ABCDE");
  EXPECT_EQ(j[1]["pid"], "0x6010");
  EXPECT_EQ(j[1]["bus"], 2);
}

TEST_F(FtdiTrigger, RegistryHasFtdiAndTheRealBusAnswers) {
  BackendRegistry reg;
  registerFtdiBackends(reg);
  const auto t = reg.names(DeviceKind::Trigger);
  EXPECT_NE(std::find(t.begin(), t.end(), "ftdi"), t.end());
  // A serial no device has: open() on the real libusb fails with a named
  // error whether or not this machine has a USB bus.
  auto p = baseParams();
  p["serial"] = "polarig-test-no-such-serial";
  auto b = reg.makeTrigger(ftdiConfig(p));
  ASSERT_TRUE(b.ok());
  Status st = b.value()->open();
  ASSERT_FALSE(st.ok());
  EXPECT_TRUE(st.error().reason == "no_device" || st.error().reason == "usb_error")
      << st.error().message;
  const auto j = drivers::probeFtdi();
  ASSERT_TRUE(j.is_array());
  std::error_code ec;
  if (!std::filesystem::exists("/dev/bus/usb", ec)) {
    EXPECT_TRUE(j.empty() || j[0].contains("error")) << j.dump();
  }
}

}  // namespace
}  // namespace polarig::drivers::ftdi
