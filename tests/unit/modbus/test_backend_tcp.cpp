// The Modbus back ends against our simulated controller over Modbus TCP on
// loopback: patterns, polarizer, strobe, hardware sequencing, exceptions,
// timeouts, a vanishing peer and recovery.
#include <iostream>

#include "harness.h"

namespace polarig::modbus_test {
namespace {

using drivers::DeviceState;
using sim::modbus::ControllerServer;
using sim::modbus::ServerOptions;

constexpr int kLeds = 150;

class ModbusTcp : public ::testing::Test {
 protected:
  void SetUp() override {
    leds = fibonacciLeds(kLeds);
    world = std::make_shared<sim::World>(SteadyClock::instance(), leds);
    ServerOptions o;
    o.settle_ns = 1 * kMillisecond;
    o.switch_ns = 20 * kMillisecond;
    o.advance_delay_ns = 5 * kMillisecond;
    auto s = ControllerServer::startTcp(world, "127.0.0.1", 0, o);
    ASSERT_TRUE(s) << s.error().message;
    server = std::move(s).value();
    port = server->port();
    ASSERT_GT(port, 0);
  }
  void TearDown() override { server.reset(); }

  std::unique_ptr<ModbusRig> rig(nlohmann::json extra = nlohmann::json::object(),
                                 nlohmann::json light_extra = nlohmann::json::object()) {
    auto r = std::make_unique<ModbusRig>(tcpParams(port, std::move(extra)), leds, std::move(light_extra));
    return r;
  }

  std::vector<Vec3> leds;
  std::shared_ptr<sim::World> world;
  std::unique_ptr<ControllerServer> server;
  int port = 0;
};

TEST(ModbusParams, ErrorsNameTheField) {
  drivers::BackendRegistry reg;
  drivers::registerModbusBackends(reg);
  auto field = [&](nlohmann::json p) {
    auto r = reg.makeLight(deviceConfig(drivers::DeviceKind::Light, "l", std::move(p)));
    return r ? std::string("ok") : r.error().field;
  };
  EXPECT_EQ(field({{"transport", "udp"}}), "test: devices[l].params.transport");
  EXPECT_EQ(field({{"transport", "tcp"}}), "test: devices[l].params.address");
  EXPECT_EQ(field({{"address", "127.0.0.1"}, {"port", 70000}}), "test: devices[l].params.port");
  EXPECT_EQ(field({{"address", "127.0.0.1"}, {"unit", 0}}), "test: devices[l].params.unit");
  EXPECT_EQ(field({{"address", "127.0.0.1"}, {"retries", "2"}}), "test: devices[l].params.retries");
  EXPECT_EQ(field({{"address", "127.0.0.1"}, {"response_timout_ms", 5}}),
            "test: devices[l].params.response_timout_ms");
  EXPECT_EQ(field({{"transport", "rtu"}}), "test: devices[l].params.device");
  EXPECT_EQ(field({{"transport", "rtu"}, {"device", "/dev/null"}, {"parity", "X"}}),
            "test: devices[l].params.parity");
  EXPECT_EQ(field({{"address", "127.0.0.1"}, {"registers", {{"pattern_selekt", 3}}}}),
            "test: devices[l].params.registers.pattern_selekt");
  EXPECT_EQ(field({{"address", "127.0.0.1"}, {"registers", {{"direct_base", nullptr}}}}),
            "test: devices[l].params.registers.direct_base");
  EXPECT_EQ(field({{"address", "127.0.0.1"}, {"registers", {{"strobe", 70000}}}}),
            "test: devices[l].params.registers.strobe");
  EXPECT_EQ(field({{"address", "127.0.0.1"}, {"port", 1502}}), "ok");
}

TEST(ModbusParams, OneSerialPortOpenedWithTwoLineSettingsIsAnError) {
  drivers::BackendRegistry reg;
  drivers::registerModbusBackends(reg);
  auto a = reg.makeLight(deviceConfig(drivers::DeviceKind::Light, "l", rtuParams("/tmp/polarig-no-such-tty")));
  ASSERT_TRUE(a) << a.error().message;
  auto same = reg.makePolarizer(deviceConfig(drivers::DeviceKind::Polarizer, "p", rtuParams("/tmp/polarig-no-such-tty")));
  EXPECT_TRUE(same) << "same settings share the port";
  auto b = reg.makeTrigger(
      deviceConfig(drivers::DeviceKind::Trigger, "t", rtuParams("/tmp/polarig-no-such-tty", {{"baud", 9600}})));
  ASSERT_FALSE(b);
  EXPECT_EQ(b.error().field, "test: devices[t].params.device");
  EXPECT_NE(b.error().message.find("already open as rtu /tmp/polarig-no-such-tty 115200 8N1"), std::string::npos)
      << b.error().message;
}

TEST_F(ModbusTcp, RigLedCountMustMatchTheController) {
  drivers::BackendRegistry reg;
  drivers::registerModbusBackends(reg);
  auto b = reg.makeLight(deviceConfig(drivers::DeviceKind::Light, "light0", tcpParams(port)));
  ASSERT_TRUE(b);
  drivers::Light light("light0", "modbus", {}, std::move(b).value(), fibonacciLeds(100));
  ASSERT_TRUE(light.open());
  Status st = light.setPattern(Pattern::full());
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().reason, "bad_config");
  EXPECT_NE(st.error().message.find("drives 150 LEDs (register 40004 (led_count, address 3)), the rig has 100"),
            std::string::npos)
      << st.error().message;
  EXPECT_EQ(server->counter("patterns_recorded"), 0u) << "nothing was written";
}

TEST_F(ModbusTcp, OpenVerifiesStatusAndReportsFaultWord) {
  server->setFaultWord(drivers::modbus::kFaultOverTemperature);
  auto r = rig();
  Status st = r->light->open();
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().reason, "controller_fault");
  EXPECT_NE(st.error().message.find("over_temperature"), std::string::npos) << st.error().message;
  EXPECT_NE(st.error().message.find("unit 1 register 40001 (status"), std::string::npos) << st.error().message;
  server->setFaultWord(0);
  EXPECT_TRUE(r->light->recover()) << "recover after the fault cleared";
  EXPECT_EQ(r->light->state(), DeviceState::Ok);
}

TEST_F(ModbusTcp, PatternsLandInTheWorld) {
  auto r = rig();
  ASSERT_TRUE(r->openAll());
  for (const Pattern& p : {Pattern::gradient(0, 1), Pattern::full(), Pattern::point(17), Pattern::gradient(2, -1),
                           Pattern::dark()}) {
    const TimeNs before = now();
    ASSERT_TRUE(r->light->setPattern(p)) << p.name();
    const TimeNs after = now();
    // Accepted means recorded: after the settle (1 ms) the World shows it.
    EXPECT_EQ(shownAt(*world, after + 1 * kMillisecond), p.name());
    EXPECT_NE(shownAt(*world, before - 1), p.name()) << "it was not already showing";
  }
  EXPECT_EQ(server->counter("patterns_unmatched"), 0u);
  // open: status, map_version, led_count, table_capacity; then per pattern
  // 150 LEDs = two writes (123 + 27) and one commit.
  EXPECT_EQ(r->light->describe()["counters"]["modbus_requests"].get<int>(), 4 + 5 * 3);
  EXPECT_EQ(r->light->describe()["counters"]["patterns_written"].get<int>(), 5);
}

TEST_F(ModbusTcp, PolarizerMovesAndReportsInPosition) {
  auto r = rig();
  ASSERT_TRUE(r->openAll());
  auto first = r->polarizer->read();
  ASSERT_TRUE(first);
  EXPECT_EQ(first->target, Polarization::Cross);
  const TimeNs t0 = now();
  ASSERT_TRUE(r->polarizer->moveTo(Polarization::Parallel));
  auto moving = r->polarizer->read();
  ASSERT_TRUE(moving);
  EXPECT_EQ(moving->target, Polarization::Parallel);
  if (now() < t0 + 15 * kMillisecond) {
    EXPECT_FALSE(moving->in_position) << "switch time is 20 ms";
  }
  TimeNs arrived = 0;
  ASSERT_TRUE(eventually([&] {
    auto x = r->polarizer->read();
    if (x && x->in_position) arrived = now();
    return x && x->in_position;
  }));
  EXPECT_GE(arrived - t0, 19 * kMillisecond);
  EXPECT_LT(arrived - t0, 200 * kMillisecond);
  const sim::PolarizerState ws = world->polarizerAt(now());
  EXPECT_EQ(ws.target, Polarization::Parallel);
  EXPECT_DOUBLE_EQ(ws.specular_fraction, 1.0);
  EXPECT_EQ(server->counter("moves"), 1u);
}

TEST_F(ModbusTcp, StrobeFiresTheWorldTriggerBus) {
  auto r = rig();
  ASSERT_TRUE(r->openAll());
  std::mutex m;
  std::vector<TimeNs> seen;
  const int token = world->addTriggerListener([&](TimeNs t) {
    std::lock_guard<std::mutex> g(m);
    seen.push_back(t);
  });
  std::vector<TimeNs> fired;
  for (int i = 0; i < 5; ++i) {
    auto t = r->trigger->fire();
    ASSERT_TRUE(t) << t.error().message;
    fired.push_back(*t);
  }
  world->removeTriggerListener(token);
  ASSERT_EQ(seen.size(), 5u);
  for (std::size_t i = 0; i < 5; ++i) {
    EXPECT_GE(seen[i], fired[i]) << "the pulse cannot precede the write";
    EXPECT_LT(seen[i] - fired[i], 20 * kMillisecond);
  }
  EXPECT_EQ(server->readRegister(drivers::modbus::RegisterMap::defaults().at(drivers::modbus::Reg::PulseCount)), 5);
}

TEST_F(ModbusTcp, TableAdvancesOnEachPulseAndReportsLiveEntry) {
  auto r = rig({}, {{"advance_delay_ms", 5}});
  ASSERT_TRUE(r->openAll());
  ASSERT_TRUE(r->light->canSequence());
  const std::vector<Pattern> table = {Pattern::dark(), Pattern::full(), Pattern::gradient(0, 1), Pattern::point(3)};
  ASSERT_TRUE(r->light->uploadTable(table));
  // Armed at entry 0, no pulse yet.
  EXPECT_EQ(shownAt(*world, now() + kMillisecond), "dark");
  auto none = r->light->liveEntry();
  ASSERT_FALSE(none);
  EXPECT_EQ(none.error().reason, "no_pulse");
  ASSERT_TRUE(r->light->recover());
  EXPECT_EQ(r->light->describe()["counters"]["reapplied"].get<int>(), 0)
      << "same link, the controller still holds the table: no re-upload";

  for (std::size_t k = 0; k < 6; ++k) {
    const std::size_t expect = k % table.size();  // wraps after the last entry
    EXPECT_EQ(shownAt(*world, now()), table[expect].name()) << "before pulse " << k;
    auto t = r->trigger->fire();
    ASSERT_TRUE(t);
    auto live = r->light->liveEntry();
    ASSERT_TRUE(live) << live.error().message;
    EXPECT_EQ(*live, expect);
    const std::string next = table[(expect + 1) % table.size()].name();
    ASSERT_TRUE(eventually([&] { return shownAt(*world, now()) == next; }, 500)) << "advance after pulse " << k;
    // Shown no earlier than the advance delay after the pulse.
    EXPECT_NE(shownAt(*world, *t + 4 * kMillisecond), next);
  }
  // A retried shot: re-arm entry 2; a pulse from any trigger on the bus counts.
  ASSERT_TRUE(r->light->selectEntry(2));
  EXPECT_EQ(shownAt(*world, now() + kMillisecond), "x+");
  world->broadcastTrigger(now());
  auto live = r->light->liveEntry();
  ASSERT_TRUE(live);
  EXPECT_EQ(*live, 2u);
  EXPECT_FALSE(r->light->selectEntry(4)) << "outside the table";
  // A direct pattern leaves sequenced mode: pulses no longer advance.
  ASSERT_TRUE(eventually([&] { return shownAt(*world, now()) == "point:3"; }, 500));
  ASSERT_TRUE(r->light->setPattern(Pattern::gradient(1, 1)));
  ASSERT_TRUE(r->trigger->fire());
  std::this_thread::sleep_for(std::chrono::milliseconds(10));
  EXPECT_EQ(shownAt(*world, now()), "y+");
  EXPECT_EQ(server->counter("pulse_overruns"), 0u);
}

TEST_F(ModbusTcp, TableLongerThanTheControllerHoldsIsRefused) {
  auto r = rig();
  ASSERT_TRUE(r->openAll());
  std::vector<Pattern> table(65, Pattern::full());
  Status st = r->light->uploadTable(table);
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().reason, "too_long");
  EXPECT_EQ(r->light->state(), DeviceState::Ok) << "a bad request is not a device fault";
}

TEST_F(ModbusTcp, ExceptionCodeFaultsNamingUnitAndRegister) {
  auto r = rig();
  ASSERT_TRUE(r->openAll());
  ASSERT_TRUE(r->light->uploadTable({Pattern::dark(), Pattern::full()}));
  server->failNext(MODBUS_EXCEPTION_ILLEGAL_DATA_ADDRESS, 1, 9);
  Status st = r->light->selectEntry(1);
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().reason, "modbus_exception");
  EXPECT_NE(st.error().message.find("light0: unit 1 register 40010 (pattern_select, address 9): Illegal data address"),
            std::string::npos)
      << st.error().message;
  EXPECT_EQ(r->light->state(), DeviceState::Fault);
  EXPECT_EQ(r->light->describe()["counters"]["modbus_exceptions"].get<int>(), 1);
  EXPECT_EQ(r->light->describe()["counters"]["modbus_retries"].get<int>(), 0) << "exceptions are not retried";
  // The link is fine: the next command works and the device is Ok again.
  ASSERT_TRUE(r->light->selectEntry(1));
  EXPECT_EQ(r->light->state(), DeviceState::Ok);

  // A map that points at a register the controller does not have: the
  // controller's own answer, not an injected one.
  auto bad = rig({{"registers", {{"polarizer_target", 600}}}});
  ASSERT_TRUE(bad->polarizer->open());
  st = bad->polarizer->moveTo(Polarization::Parallel);
  ASSERT_FALSE(st);
  EXPECT_NE(st.error().message.find("pol0: unit 1 register 40601 (polarizer_target, address 600): Illegal data address"),
            std::string::npos)
      << st.error().message;
  // Any exception code is surfaced with its meaning; the next command heals.
  server->failNext(MODBUS_EXCEPTION_SLAVE_OR_SERVER_FAILURE, 1);
  auto t = r->trigger->fire();
  ASSERT_FALSE(t);
  EXPECT_NE(t.error().message.find("trig0: unit 1 register 40006 (strobe, address 5): Slave device or server failure"),
            std::string::npos)
      << t.error().message;
  EXPECT_EQ(r->trigger->state(), DeviceState::Fault);
  EXPECT_TRUE(r->trigger->fire());
  EXPECT_EQ(r->trigger->state(), DeviceState::Ok);
}

TEST_F(ModbusTcp, WrongUnitIsAnExceptionNamingTheUnit) {
  auto r = rig({{"unit", 7}});
  Status st = r->polarizer->open();
  ASSERT_FALSE(st);
  EXPECT_NE(st.error().message.find("unit 7 register 40001 (status"), std::string::npos) << st.error().message;
}

TEST_F(ModbusTcp, NoAnswerTimesOutAfterTheConfiguredRetries) {
  auto r = rig({{"response_timeout_ms", 30}, {"retries", 2}});
  ASSERT_TRUE(r->openAll());
  server->silence(-1);
  const TimeNs t0 = now();
  Status st = r->polarizer->moveTo(Polarization::Parallel);
  const TimeNs took = now() - t0;
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().reason, "timeout");
  EXPECT_NE(st.error().message.find("unit 1 register 40008 (polarizer_target, address 7)"), std::string::npos)
      << st.error().message;
  EXPECT_NE(st.error().message.find("3 attempt(s)"), std::string::npos) << st.error().message;
  EXPECT_GE(took, 3 * 30 * kMillisecond);
  EXPECT_LT(took, 3 * 30 * kMillisecond + 300 * kMillisecond) << "bounded: attempts x timeout + reconnects";
  EXPECT_EQ(r->polarizer->state(), DeviceState::Disconnected);
  const auto c = r->polarizer->describe()["counters"];
  EXPECT_EQ(c["modbus_timeouts"].get<int>(), 3);
  EXPECT_EQ(c["modbus_retries"].get<int>(), 2);
  // The other devices on the same link see it is down without waiting.
  EXPECT_FALSE(r->light->linkUp());
  EXPECT_EQ(r->light->state(), DeviceState::Disconnected);
  // Silence while recovering: recover fails within its bound.
  EXPECT_FALSE(r->polarizer->recover());
  server->silence(0);
  ASSERT_TRUE(r->polarizer->recover());
  EXPECT_EQ(r->polarizer->state(), DeviceState::Ok);
  auto reading = r->polarizer->read();
  ASSERT_TRUE(reading);
  EXPECT_EQ(reading->target, Polarization::Cross) << "the failed move never reached the controller";
}

TEST_F(ModbusTcp, PeerVanishesMidTakeThenRecoverReapplies) {
  auto r = rig({{"response_timeout_ms", 50}, {"retries", 1}}, {{"advance_delay_ms", 2}});
  ASSERT_TRUE(r->openAll());
  const std::vector<Pattern> table = {Pattern::full(), Pattern::gradient(0, 1), Pattern::gradient(0, -1)};
  ASSERT_TRUE(r->light->uploadTable(table));
  ASSERT_TRUE(r->polarizer->moveTo(Polarization::Parallel));
  ASSERT_TRUE(r->trigger->fire());
  ASSERT_TRUE(eventually([&] { return shownAt(*world, now()) == "x+"; }, 500));

  ASSERT_TRUE(server->vanish());
  const TimeNs t0 = now();
  auto t = r->trigger->fire();
  ASSERT_FALSE(t);
  EXPECT_LT(now() - t0, 500 * kMillisecond);
  EXPECT_EQ(r->trigger->state(), DeviceState::Disconnected);
  EXPECT_FALSE(r->light->liveEntry());
  EXPECT_EQ(r->light->state(), DeviceState::Disconnected);
  EXPECT_FALSE(r->light->recover()) << "nobody there";
  EXPECT_EQ(r->light->state(), DeviceState::Disconnected);

  // Back, but power-cycled: it forgot the table and the polarizer target.
  ASSERT_TRUE(server->reappear(true));
  ASSERT_TRUE(r->trigger->recover());
  ASSERT_TRUE(r->light->recover());
  ASSERT_TRUE(r->polarizer->recover());
  for (drivers::Device* d : std::initializer_list<drivers::Device*>{r->light.get(), r->polarizer.get(), r->trigger.get()})
    EXPECT_EQ(d->state(), DeviceState::Ok) << d->id();
  const auto& map = drivers::modbus::RegisterMap::defaults();
  EXPECT_EQ(server->readRegister(map.at(drivers::modbus::Reg::TableEntries)), 3);
  // The polarizer never failed, so its wrapper stayed Ok and recover() was a
  // no-op; its next command notices the replaced link and re-applies first.
  auto reading = r->polarizer->read();
  ASSERT_TRUE(reading);
  EXPECT_EQ(reading->target, Polarization::Parallel);
  EXPECT_EQ(server->readRegister(map.at(drivers::modbus::Reg::PolarizerTarget)), 1);
  EXPECT_EQ(r->light->describe()["counters"]["reapplied"].get<int>(), 1);
  // Re-armed at the entry the host last selected (0 after the upload); the
  // sequencer re-selects the shot it retries.
  EXPECT_EQ(shownAt(*world, now() + kMillisecond), "full");
  ASSERT_TRUE(r->light->selectEntry(1));
  EXPECT_EQ(shownAt(*world, now() + kMillisecond), "x+");
  ASSERT_TRUE(r->trigger->fire());
  auto live = r->light->liveEntry();
  ASSERT_TRUE(live);
  EXPECT_EQ(*live, 1u);
  EXPECT_TRUE(eventually([&] { return shownAt(*world, now()) == "x-"; }, 500));
}

TEST_F(ModbusTcp, RoundTripPerWrite) {
  auto r = rig();
  ASSERT_TRUE(r->openAll());
  std::vector<double> us;
  for (int i = 0; i < 300; ++i) {
    ASSERT_TRUE(r->polarizer->moveTo(i % 2 ? Polarization::Parallel : Polarization::Cross));
    us.push_back(r->polarizer->describe()["counters"]["modbus_last_rtt_us"].get<double>());
  }
  std::vector<double> pattern_us;
  for (int i = 0; i < 50; ++i) {
    const TimeNs t0 = now();
    ASSERT_TRUE(r->light->setPattern(i % 2 ? Pattern::full() : Pattern::point(i)));
    pattern_us.push_back(static_cast<double>(now() - t0) / 1000.0);
  }
  std::cout << "modbus tcp: write round trip median " << median(us) << " us (max "
            << *std::max_element(us.begin(), us.end()) << "), 150-LED setPattern median " << median(pattern_us)
            << " us\n";
  RecordProperty("tcp_write_rtt_median_us", std::to_string(median(us)));
  EXPECT_LT(median(us), 5000.0);
}

}  // namespace
}  // namespace polarig::modbus_test
