// The Modbus back ends over Modbus RTU: our simulated controller on one end
// of a socat pseudo-terminal pair, the back ends on the other. (The pty
// ignores the baud rate: framing and CRC are real, line timing is not.)
#include <iostream>

#include "harness.h"

namespace polarig::modbus_test {
namespace {

using drivers::DeviceState;
using sim::modbus::ControllerServer;

class ModbusRtu : public ::testing::Test {
 protected:
  void SetUp() override {
    if (access("/usr/bin/socat", X_OK) != 0) GTEST_SKIP() << "socat is not installed (apt-get install socat)";
    pty = std::make_unique<PtyPair>(dir.path());
    ASSERT_TRUE(pty->ok()) << "socat did not create the pty pair within 3 s";
    leds = fibonacciLeds(150);
    world = std::make_shared<sim::World>(SteadyClock::instance(), leds);
    sim::modbus::ServerOptions o;
    o.advance_delay_ns = 3 * kMillisecond;
    auto s = ControllerServer::startRtu(world, pty->a(), 115200, o);
    ASSERT_TRUE(s) << s.error().message;
    server = std::move(s).value();
  }
  void TearDown() override { server.reset(); }

  TempDir dir;
  std::unique_ptr<PtyPair> pty;
  std::vector<Vec3> leds;
  std::shared_ptr<sim::World> world;
  std::unique_ptr<ControllerServer> server;
};

TEST_F(ModbusRtu, PatternPolarizerStrobeAndTable) {
  ModbusRig r(rtuParams(pty->b()), leds, {{"advance_delay_ms", 3}});
  ASSERT_TRUE(r.openAll());
  ASSERT_TRUE(r.light->setPattern(Pattern::gradient(1, -1)));
  EXPECT_EQ(shownAt(*world, now() + 2 * kMillisecond), "y-");
  ASSERT_TRUE(r.polarizer->moveTo(Polarization::Parallel));
  EXPECT_TRUE(eventually([&] {
    auto x = r.polarizer->read();
    return x && x->target == Polarization::Parallel && x->in_position;
  }));
  std::atomic<int> pulses{0};
  const int token = world->addTriggerListener([&](TimeNs) { ++pulses; });
  ASSERT_TRUE(r.light->uploadTable({Pattern::point(5), Pattern::full()}));
  EXPECT_EQ(shownAt(*world, now() + 2 * kMillisecond), "point:5");
  ASSERT_TRUE(r.trigger->fire());
  auto live = r.light->liveEntry();
  ASSERT_TRUE(live) << live.error().message;
  EXPECT_EQ(*live, 0u);
  EXPECT_TRUE(eventually([&] { return shownAt(*world, now()) == "full"; }, 500));
  world->removeTriggerListener(token);
  EXPECT_EQ(pulses.load(), 1);
}

TEST_F(ModbusRtu, ExceptionAndTimeout) {
  ModbusRig r(rtuParams(pty->b(), {{"response_timeout_ms", 40}, {"retries", 1}}), leds);
  ASSERT_TRUE(r.openAll());
  server->failNext(MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE, 1, 7);
  Status st = r.polarizer->moveTo(Polarization::Parallel);
  ASSERT_FALSE(st);
  EXPECT_NE(st.error().message.find("pol0: unit 1 register 40008 (polarizer_target, address 7): Illegal data value"),
            std::string::npos)
      << st.error().message;
  EXPECT_EQ(r.polarizer->state(), DeviceState::Fault);

  server->silence(-1);
  const TimeNs t0 = now();
  st = r.polarizer->moveTo(Polarization::Parallel);
  const TimeNs took = now() - t0;
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().reason, "timeout");
  EXPECT_GE(took, 80 * kMillisecond);
  EXPECT_LT(took, 400 * kMillisecond);
  EXPECT_EQ(r.polarizer->state(), DeviceState::Disconnected);
  server->silence(0);
  ASSERT_TRUE(r.polarizer->recover());
  ASSERT_TRUE(r.polarizer->moveTo(Polarization::Parallel));
  EXPECT_EQ(world->polarizerAt(now()).target, Polarization::Parallel);
}

TEST_F(ModbusRtu, WrongUnitIsSilenceOnASerialBus) {
  ModbusRig r(rtuParams(pty->b(), {{"unit", 9}, {"response_timeout_ms", 30}, {"retries", 0}}), leds);
  Status st = r.trigger->open();
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().reason, "timeout");
  EXPECT_NE(st.error().message.find("unit 9 register 40001 (status"), std::string::npos) << st.error().message;
  EXPECT_GE(server->counter("requests_other_unit"), 1u);
}

TEST_F(ModbusRtu, LineHangsUpThenComesBackAndRecoverReapplies) {
  ModbusRig r(rtuParams(pty->b(), {{"response_timeout_ms", 50}, {"retries", 1}}), leds);
  ASSERT_TRUE(r.openAll());
  ASSERT_TRUE(r.light->uploadTable({Pattern::full(), Pattern::dark()}));
  pty->kill();
  ASSERT_TRUE(eventually([&] { return server->counter("tty_hangups") >= 1; }, 1000))
      << "the controller notices the line is gone";
  const TimeNs t0 = now();
  EXPECT_FALSE(r.trigger->fire());
  EXPECT_LT(now() - t0, 400 * kMillisecond);
  EXPECT_EQ(r.trigger->state(), DeviceState::Disconnected);
  EXPECT_FALSE(r.light->linkUp()) << "the shared link is down for the light too";
  EXPECT_EQ(r.light->state(), DeviceState::Disconnected);
  EXPECT_FALSE(r.light->recover()) << "no line to open";

  // A new line under the same names (the adapter plugged back in); the
  // controller reopens its end by itself, the host by recover().
  pty = std::make_unique<PtyPair>(dir.path());
  ASSERT_TRUE(pty->ok());
  ASSERT_TRUE(server->reappear(true));
  ASSERT_TRUE(eventually([&] { return r.light->recover().ok(); }, 2000));
  EXPECT_EQ(r.light->describe()["counters"]["reapplied"].get<int>(), 1);
  EXPECT_EQ(shownAt(*world, now() + 2 * kMillisecond), "full");
  ASSERT_TRUE(r.trigger->recover());
  ASSERT_TRUE(r.trigger->fire());
  auto live = r.light->liveEntry();
  ASSERT_TRUE(live) << live.error().message;
  EXPECT_EQ(*live, 0u);
}

TEST_F(ModbusRtu, RoundTripPerWrite) {
  ModbusRig r(rtuParams(pty->b()), leds);
  ASSERT_TRUE(r.openAll());
  std::vector<double> us;
  for (int i = 0; i < 200; ++i) {
    ASSERT_TRUE(r.polarizer->moveTo(i % 2 ? Polarization::Parallel : Polarization::Cross));
    us.push_back(r.polarizer->describe()["counters"]["modbus_last_rtt_us"].get<double>());
  }
  std::cout << "modbus rtu (pty): write round trip median " << median(us) << " us (max "
            << *std::max_element(us.begin(), us.end()) << ")\n";
  RecordProperty("rtu_write_rtt_median_us", std::to_string(median(us)));
  EXPECT_LT(median(us), 20000.0);
}

}  // namespace
}  // namespace polarig::modbus_test
