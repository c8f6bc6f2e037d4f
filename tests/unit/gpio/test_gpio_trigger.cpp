// Trigger "gpio" against the mocked libgpiod seam: pulse timing measured on
// the mock's timestamped calls, exposure edges against real deadlines, and
// every error path named.
#include <gtest/gtest.h>

#include <algorithm>
#include <filesystem>

#include "mock_gpio_lines.h"
#include "polarig/drivers/gpio/backends.h"

namespace polarig::drivers::gpio {
namespace {

using testing::MockGpioLines;

DeviceConfig triggerConfig(nlohmann::json params) {
  DeviceConfig c;
  c.id = "trig";
  c.kind = DeviceKind::Trigger;
  c.backend = "gpio";
  c.params = std::move(params);
  c.where = "rig.json: devices[3]";
  return c;
}

nlohmann::json baseParams() {
  return {
      {"chip", "gpiochip0"},
      {"line", 17},
      {"pulse_width_us", 100},
      {"exposure_inputs", {{{"name", "cam0"}, {"line", 22}}, {{"name", "cam1"}, {"line", 23}}}}};
}

std::unique_ptr<TriggerBackend> make(const std::shared_ptr<MockGpioLines>& m,
                                     nlohmann::json params) {
  auto r = makeGpioTrigger(triggerConfig(std::move(params)), m);
  EXPECT_TRUE(r.ok()) << (r.ok() ? "" : r.error().message);
  return r.ok() ? std::move(r).value() : nullptr;
}

std::unique_ptr<TriggerOutput> wrap(std::unique_ptr<TriggerBackend> b) {
  return std::make_unique<TriggerOutput>("trig", "gpio", DeviceTiming{}, std::move(b));
}

TimeNs now() { return SteadyClock::instance().now(); }

// Widths of the pulses in the mock's record: from the start of each set(1) to
// the start of the following set(0).
std::vector<TimeNs> pulseWidths(const MockGpioLines& m, int handle) {
  std::vector<TimeNs> widths;
  TimeNs high = -1;
  for (const auto& c : m.callsOf("set")) {
    if (c.handle != handle) continue;
    if (c.value == 1) high = c.t_begin;
    if (c.value == 0 && high >= 0) {
      widths.push_back(c.t_begin - high);
      high = -1;
    }
  }
  return widths;
}

TimeNs median(std::vector<TimeNs> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

// Every wait's timeout <= deadline - (end of the call before it): the back
// end cannot have read its clock before that call returned.
void expectWaitsWithin(const MockGpioLines& m, TimeNs deadline) {
  const auto calls = m.calls();
  int waits = 0;
  for (std::size_t i = 1; i < calls.size(); ++i) {
    if (calls[i].op != "wait") continue;
    waits++;
    EXPECT_GE(calls[i].value, 0);
    EXPECT_LE(calls[i].value, std::max<TimeNs>(0, deadline - calls[i - 1].t_end))
        << "wait " << waits;
  }
  EXPECT_GT(waits, 0);
}

class GpioTrigger : public ::testing::Test {
 protected:
  void SetUp() override { m->addChip("gpiochip0", 32); }
  std::shared_ptr<MockGpioLines> m = std::make_shared<MockGpioLines>();
};

TEST_F(GpioTrigger, OpenRequestsOutputLowAndRisingEdgeInputs) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  const auto* out = m->line("gpiochip0", 17);
  ASSERT_NE(out, nullptr);
  EXPECT_TRUE(out->output);
  EXPECT_EQ(out->value, 0);
  ASSERT_NE(m->line("gpiochip0", 22), nullptr);
  EXPECT_FALSE(m->line("gpiochip0", 22)->output);
  ASSERT_NE(m->line("gpiochip0", 23), nullptr);
  b->close();
  EXPECT_EQ(m->openLines(), 0u);
  EXPECT_EQ(m->openChips(), 0u);
}

TEST_F(GpioTrigger, PulseWidthMeetsConfigAndReturnsEdgeTime) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  const int h = m->handleOf("gpiochip0", 17);
  for (int i = 0; i < 50; ++i) {
    const TimeNs before = now();
    auto t = b->fire();
    const TimeNs after = now();
    ASSERT_TRUE(t.ok()) << t.error().message;
    EXPECT_GE(t.value(), before);
    EXPECT_LE(t.value(), after);
    // The returned time is the middle of the raising call as the back end
    // timed it: its clock reads lie in [before, rise.t_begin] and
    // [rise.t_end, lower.t_begin], whatever the scheduler did.
    const auto sets = m->callsOf("set");
    const auto& rise = sets[sets.size() - 2];
    const auto& lower = sets[sets.size() - 1];
    ASSERT_EQ(rise.value, 1);
    ASSERT_EQ(lower.value, 0);
    EXPECT_GE(t.value(), before + (rise.t_end - before) / 2);
    EXPECT_LE(t.value(), rise.t_begin + (lower.t_begin - rise.t_begin) / 2);
    EXPECT_EQ(m->line("gpiochip0", 17)->value, 0) << "line left high after pulse " << i;
  }
  const auto widths = pulseWidths(*m, h);
  ASSERT_EQ(widths.size(), 50u);
  for (TimeNs w : widths) EXPECT_GE(w, 100 * kMicrosecond);  // never short
  // Spun, not slept: a sleep overruns by the timer slack (50 us) and the
  // wake-up, a spin by a clock read. The best pulse shows the mechanism
  // (one unpreempted pulse of 50 is enough); the median only catches gross
  // overruns, as the scheduler owns it on a loaded 2-core machine.
  EXPECT_LT(*std::min_element(widths.begin(), widths.end()), 120 * kMicrosecond);
  EXPECT_LT(median(widths), 600 * kMicrosecond);
  EXPECT_EQ(b->counters()["pulses"], 50);
}

TEST_F(GpioTrigger, LongPulseSleepsThenSpins) {
  auto p = baseParams();
  p["pulse_width_us"] = 3000;
  auto b = make(m, p);
  ASSERT_TRUE(b->open().ok());
  for (int i = 0; i < 20; ++i) ASSERT_TRUE(b->fire().ok());
  const auto widths = pulseWidths(*m, m->handleOf("gpiochip0", 17));
  ASSERT_EQ(widths.size(), 20u);
  for (TimeNs w : widths) EXPECT_GE(w, 3 * kMillisecond);
  // Slept to 1 ms before the end, then spun: the best pulse is exact to a
  // few us (a plain sleep to the deadline would overrun by >= the 50 us
  // timer slack on every pulse).
  // (Only the best of 20: how late a loaded machine wakes the rest is not
  // this code's to assert; the median failed at 4.012 ms under load 10.)
  EXPECT_LT(*std::min_element(widths.begin(), widths.end()), 3 * kMillisecond + 40 * kMicrosecond);
}

TEST_F(GpioTrigger, ActiveLowIsPassedToTheRequest) {
  auto p = baseParams();
  p["active_low"] = true;
  p["exposure_inputs"][0]["active_low"] = true;
  auto b = make(m, p);
  ASSERT_TRUE(b->open().ok());
  EXPECT_TRUE(m->line("gpiochip0", 17)->active_low);
  EXPECT_TRUE(m->line("gpiochip0", 22)->active_low);
  EXPECT_FALSE(m->line("gpiochip0", 23)->active_low);
}

TEST_F(GpioTrigger, ExposureEdgesArriveBeforeTheDeadline) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  auto fired = b->fire();
  ASSERT_TRUE(fired.ok());
  const TimeNs t = fired.value();
  m->scheduleEdge("gpiochip0", 22, t + 2 * kMillisecond);
  m->scheduleEdge("gpiochip0", 23, t + 4 * kMillisecond);
  const TimeNs start = now();
  auto edges = b->exposureEdges(t, t + kSecond);
  const TimeNs took = now() - start;
  ASSERT_TRUE(edges.ok()) << edges.error().message;
  ASSERT_EQ(edges->size(), 2u);
  EXPECT_EQ((*edges)[0].line, "cam0");
  EXPECT_EQ((*edges)[0].rising_ns, t + 2 * kMillisecond);
  EXPECT_EQ((*edges)[1].line, "cam1");
  EXPECT_EQ((*edges)[1].rising_ns, t + 4 * kMillisecond);
  EXPECT_LT(took, 500 * kMillisecond) << "returned at the deadline although both edges came early";
  expectWaitsWithin(*m, t + kSecond);
  const auto c = b->counters();
  EXPECT_EQ(c["edges_seen"], 2);
  EXPECT_EQ(c["edges_missing"], 0);
  EXPECT_EQ(b->info()["event_clock"], "monotonic");
}

TEST_F(GpioTrigger, MissingEdgeIsAbsentAndTheWaitEndsAtTheDeadline) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  auto fired = b->fire();
  ASSERT_TRUE(fired.ok());
  const TimeNs t = fired.value();
  m->scheduleEdge("gpiochip0", 23, t + 1 * kMillisecond);  // cam0 never exposes
  const TimeNs deadline = now() + 40 * kMillisecond;
  auto edges = b->exposureEdges(t, deadline);
  const TimeNs end = now();
  ASSERT_TRUE(edges.ok());
  ASSERT_EQ(edges->size(), 1u);
  EXPECT_EQ((*edges)[0].line, "cam1");
  EXPECT_GE(end, deadline) << "gave up before the deadline";
  // Wall time is at the scheduler's mercy on a loaded machine: this bound
  // only catches a wait that ignores the deadline (a fixed or per-input one).
  EXPECT_LT(end, deadline + 500 * kMillisecond) << "waited past the deadline";
  // The exact check: no wait asked for more than the time left when it was
  // asked.
  expectWaitsWithin(*m, deadline);
  EXPECT_EQ(b->counters()["edges_missing"], 1);
}

TEST_F(GpioTrigger, DeadlineAlreadyPastOnlyReadsWhatIsQueued) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  auto fired = b->fire();
  ASSERT_TRUE(fired.ok());
  const TimeNs t = fired.value();
  m->scheduleEdge("gpiochip0", 22, t + 10 * kMicrosecond);
  std::this_thread::sleep_for(std::chrono::milliseconds(2));
  const TimeNs start = now();
  auto edges = b->exposureEdges(t, t + 1 * kMillisecond);  // deadline is behind us
  EXPECT_LT(now() - start, 100 * kMillisecond);
  ASSERT_TRUE(edges.ok());
  ASSERT_EQ(edges->size(), 1u);
  EXPECT_EQ((*edges)[0].line, "cam0");
  for (const auto& w : m->callsOf("wait")) EXPECT_EQ(w.value, 0);
}

TEST_F(GpioTrigger, StaleExtraAndLateEdgesAreCountedNotReturned) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  const TimeNs stale = now();
  m->scheduleEdge("gpiochip0", 22, stale);  // left over from before this pulse
  std::this_thread::sleep_for(std::chrono::microseconds(200));
  auto fired = b->fire();
  ASSERT_TRUE(fired.ok());
  const TimeNs t = fired.value();
  // A deadline far beyond the 3 ms sleep below, so that a loaded machine
  // does not move the read past it.
  const TimeNs deadline = t + 300 * kMillisecond;
  m->scheduleEdge("gpiochip0", 22, t + 1 * kMillisecond);
  m->scheduleEdge("gpiochip0", 22,
                  t + 1 * kMillisecond + 500 * kMicrosecond);  // a second exposure edge
  // Too late, and by more than a loaded machine's wait overrun, so it is
  // still unqueued when the collection ends.
  m->scheduleEdge("gpiochip0", 23, deadline + 200 * kMillisecond);
  // Extras are read only when already queued behind the first edge.
  std::this_thread::sleep_for(std::chrono::milliseconds(3));
  auto edges = b->exposureEdges(t, deadline);
  ASSERT_TRUE(edges.ok());
  ASSERT_EQ(edges->size(), 1u);
  EXPECT_EQ((*edges)[0].rising_ns, t + 1 * kMillisecond);
  auto c = b->counters();
  EXPECT_EQ(c["edges_late"], 1);  // the stale one
  EXPECT_EQ(c["edges_extra"], 1);
  EXPECT_EQ(c["edges_missing"], 1);
  // The late cam1 edge shows up, counted as late, at the next pulse.
  std::this_thread::sleep_for(std::chrono::milliseconds(250));
  auto fired2 = b->fire();
  ASSERT_TRUE(fired2.ok());
  auto edges2 = b->exposureEdges(fired2.value(), fired2.value() + 5 * kMillisecond);
  ASSERT_TRUE(edges2.ok());
  EXPECT_TRUE(edges2->empty());
  EXPECT_EQ(b->counters()["edges_late"], 2);
}

TEST_F(GpioTrigger, RealtimeKernelTimestampsAreConvertedToMonotonic) {
  m->useRealtimeTimestamps(true);  // Linux < 5.7
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  auto fired = b->fire();
  ASSERT_TRUE(fired.ok());
  const TimeNs t = fired.value();
  m->scheduleEdge("gpiochip0", 22, t + 3 * kMillisecond);
  m->scheduleEdge("gpiochip0", 23, t + 3 * kMillisecond);
  auto edges = b->exposureEdges(t, t + 50 * kMillisecond);
  ASSERT_TRUE(edges.ok());
  ASSERT_EQ(edges->size(), 2u);
  // Converted with the offset read at conversion time: exact here, within
  // the clocks' drift between reads on a real system.
  EXPECT_NEAR(static_cast<double>((*edges)[0].rising_ns), static_cast<double>(t + 3 * kMillisecond),
              1e5);
  EXPECT_EQ(b->info()["event_clock"], "realtime");
}

TEST_F(GpioTrigger, NoInputsMeansNoEdgesAndNoWait) {
  auto b = make(m, {{"chip", "gpiochip0"}, {"line", 4}});
  ASSERT_TRUE(b->open().ok());
  auto fired = b->fire();
  ASSERT_TRUE(fired.ok());
  auto edges = b->exposureEdges(fired.value(), fired.value() + kSecond);
  ASSERT_TRUE(edges.ok());
  EXPECT_TRUE(edges->empty());
  EXPECT_TRUE(m->callsOf("wait").empty());
}

// A typo must not leave a default in place silently.
TEST_F(GpioTrigger, UnknownParameterIsRefusedNamingIt) {
  auto p = baseParams();
  p["pulse_width_ms"] = 1;
  auto r = makeGpioTrigger(triggerConfig(p), m);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().reason, "unknown_field");
  EXPECT_EQ(r.error().field, "rig.json: devices[3].params.pulse_width_ms");
  EXPECT_NE(r.error().message.find("pulse_width_us"), std::string::npos) << r.error().message;
}

TEST_F(GpioTrigger, ParamsThatAreNotAnObjectAreRefused) {
  auto r = makeGpioTrigger(triggerConfig(nlohmann::json::array({1, 2})), m);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().reason, "bad_type");
  EXPECT_EQ(r.error().field, "rig.json: devices[3].params");
}

TEST_F(GpioTrigger, MissingChipNamesChipAndField) {
  auto p = baseParams();
  p["chip"] = "gpiochip7";
  auto b = make(m, p);
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "no_such_chip");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.chip");
  EXPECT_NE(st.error().message.find("gpiochip7"), std::string::npos) << st.error().message;
  EXPECT_EQ(st.error().device, "trig");
}

TEST_F(GpioTrigger, MissingInputChipNamesTheInput) {
  auto p = baseParams();
  p["exposure_inputs"][1]["chip"] = "gpiochip5";
  auto b = make(m, p);
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "no_such_chip");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.exposure_inputs[1].chip");
  EXPECT_EQ(m->openLines(), 0u) << "a failed open must release what it requested";
}

TEST_F(GpioTrigger, LineOutOfRangeNamesLineCountAndField) {
  auto p = baseParams();
  p["line"] = 40;
  auto b = make(m, p);
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "no_such_line");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.line");
  EXPECT_NE(st.error().message.find("line 40"), std::string::npos) << st.error().message;
  EXPECT_NE(st.error().message.find("32 lines"), std::string::npos) << st.error().message;
}

TEST_F(GpioTrigger, BusyOutputLineIsNamed) {
  m->setBusy("gpiochip0", 17);
  auto b = make(m, baseParams());
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "line_busy");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.line");
  EXPECT_NE(st.error().message.find("line 17"), std::string::npos) << st.error().message;
  EXPECT_NE(st.error().message.find("gpiochip0"), std::string::npos) << st.error().message;
}

TEST_F(GpioTrigger, BusyInputLineIsNamedAndNothingStaysRequested) {
  m->setBusy("gpiochip0", 23);
  auto b = make(m, baseParams());
  Status st = b->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "line_busy");
  EXPECT_EQ(st.error().field, "rig.json: devices[3].params.exposure_inputs[1].line");
  EXPECT_NE(st.error().message.find("cam1"), std::string::npos) << st.error().message;
  EXPECT_EQ(m->openLines(), 0u);
  EXPECT_EQ(m->openChips(), 0u);
}

TEST_F(GpioTrigger, VanishedChipDisconnectsAndRecoverReRequests) {
  auto dev = wrap(make(m, baseParams()));
  ASSERT_TRUE(dev->open().ok());
  ASSERT_TRUE(dev->fire().ok());
  const int requests = m->requests();
  m->vanish("gpiochip0");
  auto r = dev->fire();
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().reason, "disconnected");
  EXPECT_EQ(dev->state(), DeviceState::Disconnected);
  EXPECT_FALSE(dev->linkUp());
  // While the chip is gone recover fails and says why.
  Status rec = dev->recover();
  ASSERT_FALSE(rec.ok());
  EXPECT_EQ(rec.error().reason, "no_such_chip");
  m->reappear("gpiochip0");
  ASSERT_TRUE(dev->recover().ok());
  EXPECT_EQ(dev->state(), DeviceState::Ok);
  EXPECT_EQ(m->requests(), requests + 3) << "recover re-requests the output and both inputs";
  ASSERT_TRUE(dev->fire().ok());
}

TEST_F(GpioTrigger, ChipVanishingWhileWaitingForEdges) {
  auto dev = wrap(make(m, baseParams()));
  ASSERT_TRUE(dev->open().ok());
  auto fired = dev->fire();
  ASSERT_TRUE(fired.ok());
  m->vanish("gpiochip0");
  auto edges = dev->exposureEdges(fired.value(), fired.value() + 10 * kMillisecond);
  ASSERT_FALSE(edges.ok());
  EXPECT_EQ(edges.error().reason, "disconnected");
  EXPECT_EQ(edges.error().field, "rig.json: devices[3].params.exposure_inputs[0].line");
  EXPECT_EQ(dev->state(), DeviceState::Disconnected);
}

TEST_F(GpioTrigger, RaiseFailureIsReported) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  m->failSets(EIO, 1);
  auto r = b->fire();
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().reason, "gpio_error");
  EXPECT_NE(r.error().message.find("cannot raise"), std::string::npos) << r.error().message;
  EXPECT_EQ(m->line("gpiochip0", 17)->value, 0);
  EXPECT_EQ(b->counters()["pulses"], 0);
}

TEST_F(GpioTrigger, FailedLowerIsRetriedOnce) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  m->failSetsAfter(1, EIO, 1);  // raise ok, first lower fails, retry ok
  ASSERT_TRUE(b->fire().ok());
  EXPECT_EQ(m->line("gpiochip0", 17)->value, 0);
  EXPECT_EQ(m->callsOf("set").size(), 3u);
}

TEST_F(GpioTrigger, LowerFailingTwiceSaysTheLineMayBeLeftActive) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  m->failSetsAfter(1, EIO, 2);
  auto r = b->fire();
  ASSERT_FALSE(r.ok());
  EXPECT_NE(r.error().message.find("may be left active"), std::string::npos) << r.error().message;
  EXPECT_EQ(m->line("gpiochip0", 17)->value, 1);  // what the mock's pin is left at
}

TEST_F(GpioTrigger, BadParamsNameTheField) {
  struct Case {
    nlohmann::json params;
    std::string field;
  };
  const std::vector<Case> cases = {
      {{{"line", 17}}, "rig.json: devices[3].params.chip"},
      {{{"chip", "gpiochip0"}}, "rig.json: devices[3].params.line"},
      {{{"chip", "gpiochip0"}, {"line", -1}}, "rig.json: devices[3].params.line"},
      {{{"chip", "gpiochip0"}, {"line", "17"}}, "rig.json: devices[3].params.line"},
      {{{"chip", "gpiochip0"}, {"line", 17}, {"pulse_width_us", 0}},
       "rig.json: devices[3].params.pulse_width_us"},
      {{{"chip", "gpiochip0"}, {"line", 17}, {"active_low", 1}},
       "rig.json: devices[3].params.active_low"},
      {{{"chip", "gpiochip0"}, {"line", 17}, {"exposure_inputs", 3}},
       "rig.json: devices[3].params.exposure_inputs"},
      {{{"chip", "gpiochip0"}, {"line", 17}, {"exposure_inputs", {{{"line", 3}}}}},
       "rig.json: devices[3].params.exposure_inputs[0].name"},
      {{{"chip", "gpiochip0"}, {"line", 17}, {"exposure_inputs", {{{"name", "a"}, {"line", 17}}}}},
       "rig.json: devices[3].params.exposure_inputs[0].line"},
      {{{"chip", "gpiochip0"},
        {"line", 17},
        {"exposure_inputs", {{{"name", "a"}, {"line", 3}}, {{"name", "a"}, {"line", 4}}}}},
       "rig.json: devices[3].params.exposure_inputs[1].name"},
  };
  for (const Case& c : cases) {
    auto r = makeGpioTrigger(triggerConfig(c.params), m);
    ASSERT_FALSE(r.ok()) << c.params.dump();
    EXPECT_EQ(r.error().code, ErrorCode::InvalidParams) << c.params.dump();
    EXPECT_EQ(r.error().field, c.field) << c.params.dump() << ": " << r.error().message;
  }
}

TEST_F(GpioTrigger, RegistryHasGpioBackends) {
  BackendRegistry reg;
  registerGpioBackends(reg);
  const auto t = reg.names(DeviceKind::Trigger);
  const auto p = reg.names(DeviceKind::Polarizer);
  EXPECT_NE(std::find(t.begin(), t.end(), "gpio"), t.end());
  EXPECT_NE(std::find(p.begin(), p.end(), "gpio-lc"), p.end());
  // The registry's factory uses the real libgpiod: on this machine's absent
  // chip, open() must fail with a named error, not crash.
  DeviceConfig c = triggerConfig({{"chip", "gpiochip-polarig-test-none"}, {"line", 0}});
  auto b = reg.makeTrigger(c);
  ASSERT_TRUE(b.ok());
  Status st = b.value()->open();
  ASSERT_FALSE(st.ok());
  EXPECT_EQ(st.error().reason, "no_such_chip");
}

TEST_F(GpioTrigger, ProbeListsChipsAndLineUse) {
  auto b = make(m, baseParams());
  ASSERT_TRUE(b->open().ok());
  const auto j = probeGpio(*m);
  ASSERT_EQ(j.size(), 1u);
  EXPECT_EQ(j[0]["name"], "gpiochip0");
  EXPECT_EQ(j[0]["num_lines"], 32);
  EXPECT_EQ(j[0]["lines"][17]["used"], true);
  EXPECT_EQ(j[0]["lines"][17]["direction"], "output");
  EXPECT_EQ(j[0]["lines"][16]["used"], false);
}

TEST(GpioProbeReal, MatchesDevGpiochipNodes) {
  bool any = false;
  std::error_code ec;
  for (const auto& e : std::filesystem::directory_iterator("/dev", ec))
    if (e.path().filename().string().rfind("gpiochip", 0) == 0) any = true;
  const auto j = drivers::probeGpio();
  ASSERT_TRUE(j.is_array());
  EXPECT_EQ(j.empty(), !any) << j.dump();
}

}  // namespace
}  // namespace polarig::drivers::gpio
