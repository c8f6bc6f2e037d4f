// Against Modbus code nobody here wrote: (a) our back ends as master against
// a pymodbus 3.0 server (pymodbus_controller.py, which logs every write it
// accepted); (b) mbpoll as master against our simulated controller.
#include <iostream>
#include <cstdio>
#include <map>

#include "harness.h"

namespace polarig::modbus_test {
namespace {

using sim::modbus::ControllerServer;

constexpr const char* kPython = "/usr/bin/python3";  // Debian's, which has pymodbus (not pyenv's)
constexpr int kLeds = 150;

bool havePymodbus() {
  if (access(kPython, X_OK) != 0) return false;
  return runCommand({kPython, "-c", "import pymodbus.server, pymodbus.datastore"}, 10000).first == 0;
}

std::vector<nlohmann::json> readLog(const std::string& path) {
  std::vector<nlohmann::json> out;
  std::ifstream in(path);
  std::string line;
  while (std::getline(in, line))
    if (!line.empty()) out.push_back(nlohmann::json::parse(line));
  return out;
}

std::vector<int> quantized(const Pattern& p, const std::vector<Vec3>& leds) {
  std::vector<int> v;
  for (float f : p.intensities(leds)) v.push_back(drivers::modbus::intensityToRegister(f));
  return v;
}

bool tcpAccepts(int port) {
  const int s = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in sa{};
  sa.sin_family = AF_INET;
  sa.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  sa.sin_port = htons(static_cast<std::uint16_t>(port));
  const bool ok = connect(s, reinterpret_cast<sockaddr*>(&sa), sizeof sa) == 0;
  ::close(s);
  return ok;
}

class Pymodbus : public ::testing::Test {
 protected:
  void SetUp() override {
    if (!havePymodbus()) GTEST_SKIP() << "pymodbus is not importable by " << kPython << " (apt-get install python3-pymodbus)";
    leds = fibonacciLeds(kLeds);
    log = dir.path() + "/writes.jsonl";
    script = std::string(POLARIG_MODBUS_TEST_DIR) + "/pymodbus_controller.py";
  }
  TempDir dir;
  std::vector<Vec3> leds;
  std::string log, script;
};

TEST_F(Pymodbus, BackEndsAsMasterOverTcp) {
  const int port = freePort();
  Child peer({kPython, script, "--log", log, "--leds", std::to_string(kLeds), "--tcp", std::to_string(port),
              "--lifetime", "40"},
             dir.path() + "/pymodbus.out");
  ASSERT_TRUE(peer.started());
  ASSERT_TRUE(eventually([&] { return tcpAccepts(port) || !peer.running(); }, 10000));
  ASSERT_TRUE(peer.running()) << "pymodbus server exited; see its output";

  ModbusRig r(tcpParams(port, {{"response_timeout_ms", 500}}), leds);
  Status st = r.openAll();
  ASSERT_TRUE(st) << st.error().message;
  ASSERT_TRUE(r.light->setPattern(Pattern::point(7)));
  ASSERT_TRUE(r.light->setPattern(Pattern::gradient(2, 1)));
  ASSERT_TRUE(r.polarizer->moveTo(Polarization::Parallel));
  EXPECT_TRUE(eventually([&] {
    auto x = r.polarizer->read();
    return x && x->target == Polarization::Parallel && x->in_position;
  }));
  ASSERT_TRUE(r.light->uploadTable({Pattern::full(), Pattern::gradient(0, -1)}));
  for (std::size_t k = 0; k < 3; ++k) {
    ASSERT_TRUE(r.trigger->fire());
    auto live = r.light->liveEntry();
    ASSERT_TRUE(live) << live.error().message;
    EXPECT_EQ(*live, k % 2);
  }
  ASSERT_TRUE(r.light->selectEntry(1));
  ASSERT_TRUE(r.trigger->fire());
  auto live = r.light->liveEntry();
  ASSERT_TRUE(live);
  EXPECT_EQ(*live, 1u);

  // What pymodbus says arrived, in order.
  const auto events = readLog(log);
  std::vector<nlohmann::json> applies, moves, tables, strobes;
  for (const auto& e : events) {
    if (e["op"] == "apply") applies.push_back(e);
    if (e["op"] == "move") moves.push_back(e);
    if (e["op"] == "table") tables.push_back(e);
    if (e["op"] == "strobe") strobes.push_back(e);
  }
  ASSERT_EQ(applies.size(), 2u);
  EXPECT_EQ(applies[0]["values"].get<std::vector<int>>(), quantized(Pattern::point(7), leds));
  EXPECT_EQ(applies[1]["values"].get<std::vector<int>>(), quantized(Pattern::gradient(2, 1), leds));
  ASSERT_EQ(moves.size(), 1u);
  EXPECT_EQ(moves[0]["target"], 1);
  ASSERT_EQ(tables.size(), 1u);
  ASSERT_EQ(tables[0]["entries"].size(), 2u);
  EXPECT_EQ(tables[0]["entries"][1].get<std::vector<int>>(), quantized(Pattern::gradient(0, -1), leds));
  EXPECT_EQ(strobes.size(), 4u);

  // pymodbus's own exception for an address outside its block.
  ModbusRig bad(tcpParams(port, {{"registers", {{"polarizer_in_position", 60000}}}}), leds);
  ASSERT_TRUE(bad.polarizer->open());
  auto reading = bad.polarizer->read();
  ASSERT_FALSE(reading);
  EXPECT_NE(reading.error().message.find("pol0: unit 1 register 460001 (polarizer_in_position, address 60000): Illegal data address"),
            std::string::npos)
      << reading.error().message;

  std::vector<double> us;
  for (int i = 0; i < 50; ++i) {
    ASSERT_TRUE(r.polarizer->moveTo(i % 2 ? Polarization::Parallel : Polarization::Cross));
    us.push_back(r.polarizer->describe()["counters"]["modbus_last_rtt_us"].get<double>());
  }
  std::cout << "modbus tcp vs pymodbus: write round trip median " << median(us) << " us\n";
}

TEST_F(Pymodbus, BackEndsAsMasterOverRtu) {
  if (access("/usr/bin/socat", X_OK) != 0) GTEST_SKIP() << "socat is not installed";
  if (runCommand({kPython, "-c", "import serial"}, 10000).first != 0)
    GTEST_SKIP() << "pymodbus RTU needs pyserial, not importable by " << kPython << " (apt-get install python3-serial)";
  PtyPair pty(dir.path());
  ASSERT_TRUE(pty.ok());
  Child peer({kPython, script, "--log", log, "--leds", std::to_string(kLeds), "--rtu", pty.a(), "--lifetime", "40"},
             dir.path() + "/pymodbus.out");
  ModbusRig r(rtuParams(pty.b(), {{"response_timeout_ms", 300}}), leds);
  ASSERT_TRUE(eventually([&] { return r.polarizer->open().ok(); }, 10000));
  ASSERT_TRUE(r.openAll());
  ASSERT_TRUE(r.light->setPattern(Pattern::full()));
  ASSERT_TRUE(r.polarizer->moveTo(Polarization::Parallel));
  ASSERT_TRUE(r.light->uploadTable({Pattern::gradient(1, 1), Pattern::point(9)}));
  ASSERT_TRUE(r.trigger->fire());
  ASSERT_TRUE(r.trigger->fire());
  auto live = r.light->liveEntry();
  ASSERT_TRUE(live) << live.error().message;
  EXPECT_EQ(*live, 1u);
  std::vector<int> applied;
  int moves = 0, strobes = 0;
  for (const auto& e : readLog(log)) {
    if (e["op"] == "apply") applied = e["values"].get<std::vector<int>>();
    moves += e["op"] == "move";
    strobes += e["op"] == "strobe";
  }
  EXPECT_EQ(applied, quantized(Pattern::full(), leds));
  EXPECT_EQ(moves, 1);
  EXPECT_EQ(strobes, 2);
  std::vector<double> us;
  for (int i = 0; i < 50; ++i) {
    ASSERT_TRUE(r.polarizer->moveTo(i % 2 ? Polarization::Parallel : Polarization::Cross));
    us.push_back(r.polarizer->describe()["counters"]["modbus_last_rtt_us"].get<double>());
  }
  std::cout << "modbus rtu (pty) vs pymodbus: write round trip median " << median(us) << " us\n";
}

class Mbpoll : public ::testing::Test {
 protected:
  void SetUp() override {
    if (access("/usr/bin/mbpoll", X_OK) != 0) GTEST_SKIP() << "mbpoll is not installed (apt-get install mbpoll)";
    leds = fibonacciLeds(kLeds);
    world = std::make_shared<sim::World>(SteadyClock::instance(), leds);
  }
  // mbpoll prints "[ref]: \tvalue" per register. (No std::regex: GCC 12's
  // trips -Wmaybe-uninitialized in sanitizer builds.)
  static std::map<int, int> values(const std::string& out) {
    std::map<int, int> v;
    std::istringstream in(out);
    std::string line;
    while (std::getline(in, line)) {
      int ref = 0, value = 0;
      if (std::sscanf(line.c_str(), "[%d]: %d", &ref, &value) == 2) v[ref] = value;
    }
    return v;
  }
  std::vector<Vec3> leds;
  std::shared_ptr<sim::World> world;
};

TEST_F(Mbpoll, MasterAgainstOurControllerOverTcp) {
  auto s = ControllerServer::startTcp(world, "127.0.0.1", 0);
  ASSERT_TRUE(s) << s.error().message;
  auto& server = *s.value();
  const std::string port = std::to_string(server.port());
  // -0: PDU (wire) addresses, as in the map; -1: poll once.
  auto [rc, out] = runCommand({"/usr/bin/mbpoll", "-m", "tcp", "-a", "1", "-0", "-r", "0", "-c", "5", "-t", "4",
                               "-1", "-o", "1", "-p", port, "127.0.0.1"});
  ASSERT_EQ(rc, 0) << out;
  auto v = values(out);
  ASSERT_EQ(v.count(0), 1u) << out;
  EXPECT_TRUE(v[0] & drivers::modbus::kStatusReady) << out;
  EXPECT_EQ(v[2], drivers::modbus::kMapVersion) << out;
  EXPECT_EQ(v[3], kLeds) << out;
  EXPECT_EQ(v[4], 64) << out;

  std::tie(rc, out) = runCommand({"/usr/bin/mbpoll", "-m", "tcp", "-a", "1", "-0", "-r", "7", "-t", "4", "-1",
                                  "-o", "1", "-p", port, "127.0.0.1", "1"});
  ASSERT_EQ(rc, 0) << out;
  EXPECT_EQ(world->polarizerAt(now()).target, Polarization::Parallel);
  EXPECT_EQ(server.counter("moves"), 1u);
  EXPECT_TRUE(eventually([&] { return world->polarizerAt(now()).in_position; }, 500));
  std::tie(rc, out) = runCommand({"/usr/bin/mbpoll", "-m", "tcp", "-a", "1", "-0", "-r", "7", "-c", "2", "-t", "4",
                                  "-1", "-o", "1", "-p", port, "127.0.0.1"});
  ASSERT_EQ(rc, 0) << out;
  v = values(out);
  EXPECT_EQ(v[7], 1) << out;
  EXPECT_EQ(v[8], 1) << "in position" << out;

  // Writing a read-only register: our controller answers illegal address,
  // and mbpoll reports it.
  std::tie(rc, out) = runCommand({"/usr/bin/mbpoll", "-m", "tcp", "-a", "1", "-0", "-r", "0", "-t", "4", "-1",
                                  "-o", "1", "-p", port, "127.0.0.1", "5"});
  EXPECT_NE(rc, 0) << out;
  EXPECT_NE(out.find("Illegal data address"), std::string::npos) << out;
  EXPECT_EQ(server.counter("exceptions_address"), 1u);
}

TEST_F(Mbpoll, MasterAgainstOurControllerOverRtu) {
  if (access("/usr/bin/socat", X_OK) != 0) GTEST_SKIP() << "socat is not installed";
  TempDir dir;
  PtyPair pty(dir.path());
  ASSERT_TRUE(pty.ok());
  auto s = ControllerServer::startRtu(world, pty.a(), 115200);
  ASSERT_TRUE(s) << s.error().message;
  auto [rc, out] = runCommand({"/usr/bin/mbpoll", "-m", "rtu", "-b", "115200", "-P", "none", "-a", "1", "-0", "-r",
                               "7", "-t", "4", "-1", "-o", "1", pty.b(), "1"});
  ASSERT_EQ(rc, 0) << out;
  EXPECT_EQ(world->polarizerAt(now()).target, Polarization::Parallel);
  std::tie(rc, out) = runCommand({"/usr/bin/mbpoll", "-m", "rtu", "-b", "115200", "-P", "none", "-a", "1", "-0",
                                  "-r", "0", "-t", "4", "-1", "-o", "1", pty.b()});
  ASSERT_EQ(rc, 0) << out;
  auto v = values(out);
  EXPECT_TRUE(v[0] & drivers::modbus::kStatusReady) << out;
}

}  // namespace
}  // namespace polarig::modbus_test
