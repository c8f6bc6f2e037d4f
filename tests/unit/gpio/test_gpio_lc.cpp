// Polarizer "gpio-lc" against the mocked seam: levels per target, the
// settle clock (no sensor), enable/complement lines, errors, recover.
#include <gtest/gtest.h>

#include <thread>

#include "mock_gpio_lines.h"
#include "polarig/drivers/gpio/backends.h"

namespace polarig::drivers::gpio {
namespace {

using testing::MockGpioLines;

DeviceConfig lcConfig(nlohmann::json params) {
  DeviceConfig c;
  c.id = "pol";
  c.kind = DeviceKind::Polarizer;
  c.backend = "gpio-lc";
  c.params = std::move(params);
  c.where = "rig.json: devices[2]";
  return c;
}

class GpioLc : public ::testing::Test {
 protected:
  void SetUp() override { m->addChip("gpiochip1", 16); }
  std::unique_ptr<PolarizerBackend> make(nlohmann::json params) {
    auto r = makeGpioLcPolarizer(lcConfig(std::move(params)), m);
    EXPECT_TRUE(r.ok()) << (r.ok() ? "" : r.error().message);
    return r.ok() ? std::move(r).value() : nullptr;
  }
  std::shared_ptr<MockGpioLines> m = std::make_shared<MockGpioLines>();
};

TEST_F(GpioLc, LevelsFollowTargetAndCrossLevel) {
  auto b = make({{"chip", "gpiochip1"}, {"line", 5}, {"cross_level", 1}, {"switch_ms", 10}});
  ASSERT_TRUE(b->open().ok());
  EXPECT_EQ(m->line("gpiochip1", 5)->value, 1) << "opens at cross";
  ASSERT_TRUE(b->moveTo(Polarization::Parallel).ok());
  EXPECT_EQ(m->line("gpiochip1", 5)->value, 0);
  ASSERT_TRUE(b->moveTo(Polarization::Cross).ok());
  EXPECT_EQ(m->line("gpiochip1", 5)->value, 1);
  EXPECT_EQ(b->counters()["switches"], 2);
}

TEST_F(GpioLc, InPositionOnlyAfterSwitchTime) {
  auto b = make({{"chip", "gpiochip1"}, {"line", 5}, {"switch_ms", 30}});
  ASSERT_TRUE(b->open().ok());
  ASSERT_TRUE(b->moveTo(Polarization::Parallel).ok());
  const TimeNs moved = SteadyClock::instance().now();
  auto r = b->read();
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->target, Polarization::Parallel);
  if (SteadyClock::instance().now() - moved < 25 * kMillisecond) {
    EXPECT_FALSE(r->in_position);
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(35));
  r = b->read();
  ASSERT_TRUE(r.ok());
  EXPECT_TRUE(r->in_position);
}

TEST_F(GpioLc, RepeatedTargetKeepsTheSettleClock) {
  auto b = make({{"chip", "gpiochip1"}, {"line", 5}, {"switch_ms", 30}});
  ASSERT_TRUE(b->open().ok());
  ASSERT_TRUE(b->moveTo(Polarization::Parallel).ok());
  std::this_thread::sleep_for(std::chrono::milliseconds(35));
  const auto sets = m->callsOf("set").size();
  ASSERT_TRUE(b->moveTo(Polarization::Parallel).ok());
  EXPECT_EQ(m->callsOf("set").size(), sets) << "no line change for the same target";
  auto r = b->read();
  ASSERT_TRUE(r.ok());
  EXPECT_TRUE(r->in_position);
}

TEST_F(GpioLc, ComplementAndEnableLines) {
  auto b = make({{"chip", "gpiochip1"},
                 {"line", 5},
                 {"complement_line", 6},
                 {"enable_line", 7},
                 {"switch_ms", 1}});
  ASSERT_TRUE(b->open().ok());
  EXPECT_EQ(m->line("gpiochip1", 5)->value, 0);
  EXPECT_EQ(m->line("gpiochip1", 6)->value, 1);
  EXPECT_EQ(m->line("gpiochip1", 7)->value, 1);
  ASSERT_TRUE(b->moveTo(Polarization::Parallel).ok());
  EXPECT_EQ(m->line("gpiochip1", 5)->value, 1);
  EXPECT_EQ(m->line("gpiochip1", 6)->value, 0);
  const int enable = m->handleOf("gpiochip1", 7);
  b->close();
  bool disabled = false;
  for (const auto& c : m->callsOf("set"))
    if (c.handle == enable && c.value == 0) disabled = true;
  EXPECT_TRUE(disabled) << "drive enable lowered at close";
  EXPECT_EQ(m->openLines(), 0u);
}

TEST_F(GpioLc, SwitchTimeIsRequiredAndParamsNamed) {
  struct Case {
    nlohmann::json params;
    std::string field;
  };
  const std::vector<Case> cases = {
      {{{"chip", "gpiochip1"}, {"line", 5}}, "rig.json: devices[2].params.switch_ms"},
      {{{"line", 5}, {"switch_ms", 5}}, "rig.json: devices[2].params.chip"},
      {{{"chip", "gpiochip1"}, {"switch_ms", 5}}, "rig.json: devices[2].params.line"},
      {{{"chip", "gpiochip1"}, {"line", 5}, {"switch_ms", 5}, {"cross_level", 2}},
       "rig.json: devices[2].params.cross_level"},
      {{{"chip", "gpiochip1"}, {"line", 5}, {"switch_ms", -1}},
       "rig.json: devices[2].params.switch_ms"},
      {{{"chip", "gpiochip1"}, {"line", 5}, {"switch_ms", 5}, {"complement_line", 5}},
       "rig.json: devices[2].params.complement_line"},
  };
  for (const Case& c : cases) {
    auto r = makeGpioLcPolarizer(lcConfig(c.params), m);
    ASSERT_FALSE(r.ok()) << c.params.dump();
    EXPECT_EQ(r.error().code, ErrorCode::InvalidParams);
    EXPECT_EQ(r.error().field, c.field) << r.error().message;
  }
}

TEST_F(GpioLc, MissingChipBusyAndOutOfRangeLinesAreNamed) {
  {
    auto b = make({{"chip", "gpiochip9"}, {"line", 5}, {"switch_ms", 5}});
    Status st = b->open();
    ASSERT_FALSE(st.ok());
    EXPECT_EQ(st.error().reason, "no_such_chip");
    EXPECT_EQ(st.error().field, "rig.json: devices[2].params.chip");
  }
  {
    m->setBusy("gpiochip1", 7);
    auto b = make({{"chip", "gpiochip1"}, {"line", 5}, {"enable_line", 7}, {"switch_ms", 5}});
    Status st = b->open();
    ASSERT_FALSE(st.ok());
    EXPECT_EQ(st.error().reason, "line_busy");
    EXPECT_EQ(st.error().field, "rig.json: devices[2].params.enable_line");
    EXPECT_EQ(m->openLines(), 0u);
  }
  {
    auto b = make({{"chip", "gpiochip1"}, {"line", 16}, {"switch_ms", 5}});
    Status st = b->open();
    ASSERT_FALSE(st.ok());
    EXPECT_EQ(st.error().reason, "no_such_line");
    EXPECT_EQ(st.error().field, "rig.json: devices[2].params.line");
    EXPECT_NE(st.error().message.find("16 lines"), std::string::npos) << st.error().message;
  }
}

TEST_F(GpioLc, VanishedChipDisconnectsAndRecovers) {
  Polarizer dev("pol", "gpio-lc", DeviceTiming{},
                make({{"chip", "gpiochip1"}, {"line", 5}, {"switch_ms", 1}}));
  ASSERT_TRUE(dev.open().ok());
  m->vanish("gpiochip1");
  Status st = dev.moveTo(Polarization::Parallel);
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "disconnected");
  EXPECT_EQ(dev.state(), DeviceState::Disconnected);
  EXPECT_FALSE(dev.recover().ok());
  m->reappear("gpiochip1");
  ASSERT_TRUE(dev.recover().ok());
  EXPECT_EQ(dev.state(), DeviceState::Ok);
  ASSERT_TRUE(dev.moveTo(Polarization::Parallel).ok());
  EXPECT_EQ(m->line("gpiochip1", 5)->value, 1);
}

TEST_F(GpioLc, ReadNoticesAVanishedChip) {
  Polarizer dev("pol", "gpio-lc", DeviceTiming{},
                make({{"chip", "gpiochip1"}, {"line", 5}, {"switch_ms", 1}}));
  ASSERT_TRUE(dev.open().ok());
  m->vanish("gpiochip1");
  auto r = dev.read();
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().reason, "disconnected");
  EXPECT_EQ(dev.state(), DeviceState::Disconnected);
}

TEST_F(GpioLc, FailedMoveIsReDrivenNextTime) {
  auto b = make({{"chip", "gpiochip1"}, {"line", 5}, {"complement_line", 6}, {"switch_ms", 1}});
  ASSERT_TRUE(b->open().ok());
  m->failSetsAfter(1, EIO, 1);  // main line switches, complement fails
  ASSERT_FALSE(b->moveTo(Polarization::Parallel).ok());
  ASSERT_TRUE(b->moveTo(Polarization::Parallel).ok());
  EXPECT_EQ(m->line("gpiochip1", 5)->value, 1);
  EXPECT_EQ(m->line("gpiochip1", 6)->value, 0);
}

}  // namespace
}  // namespace polarig::drivers::gpio
