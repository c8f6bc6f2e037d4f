// The rig config fails at load, naming the file and the field: protocols
// against the rig's LEDs, storage modes and group.
#include "polarig/config/rig_config.h"

#include <gtest/gtest.h>

#include <cmath>

namespace polarig::config {
namespace {

using nlohmann::json;

// The embedded sim rig with its LEDs and storage section replaced.
json rigJson(const json& leds, const json& storage = json::object()) {
  json j = {{"name", "test"}, {"leds", leds}};
  j["devices"] = json::array();
  const json cal = {{"width", 64}, {"height", 48}, {"fx", 100}, {"fy", 100}};
  j["devices"].push_back({{"id", "cam0"}, {"kind", "camera"}, {"backend", "sim"}, {"calibration", cal}});
  j["devices"].push_back({{"id", "light"}, {"kind", "light"}, {"backend", "sim"}});
  j["devices"].push_back({{"id", "pol"}, {"kind", "polarizer"}, {"backend", "sim"}});
  j["devices"].push_back({{"id", "trig"}, {"kind", "trigger"}, {"backend", "sim"}});
  json st = {{"root", "/tmp/polarig-config-test"}};
  st.update(storage);
  j["storage"] = st;
  return j;
}

RigConfig parse(const json& j) { return parseRig(j.dump(), "/etc/polarig/rig.json", "/etc/polarig"); }

std::string errorOf(const json& j) {
  try {
    parse(j);
  } catch (const ConfigError& e) {
    return e.what();
  }
  return "";
}

double angleDeg(const Vec3& a, const Vec3& b) {
  return std::acos(std::min(1.0, a[0] * b[0] + a[1] * b[1] + a[2] * b[2])) * 180.0 / M_PI;
}

TEST(ConfigProtocols, Lambertian3NamesTheDefaultSpheresLedsOnTheDefaultSphere) {
  const RigConfig rig = parse(rigJson({{"layout", "fibonacci"}, {"count", 156}}));
  const CaptureProtocol& p = rig.protocols.at("lambertian-3");
  ASSERT_EQ(p.shots.size(), 3u);
  EXPECT_EQ(p.shots[0].pattern.name(), "point:48");
  EXPECT_EQ(p.shots[1].pattern.name(), "point:58");
  EXPECT_EQ(p.shots[2].pattern.name(), "point:121");
}

TEST(ConfigProtocols, Lambertian3ChoosesTheNearestLedsOnASmallerRig) {
  // 40 LEDs: point:121 does not exist; the rig's LEDs nearest to the three
  // directions are used, each within the lattice's spacing (~32 deg here).
  const RigConfig rig = parse(rigJson({{"layout", "fibonacci"}, {"count", 40}}));
  const CaptureProtocol& p = rig.protocols.at("lambertian-3");
  const auto reference = fibonacciSphere(156);
  const int wanted[3] = {48, 58, 121};
  for (int i = 0; i < 3; ++i) {
    ASSERT_EQ(p.shots[static_cast<std::size_t>(i)].pattern.kind, Pattern::Kind::Point);
    const int led = p.shots[static_cast<std::size_t>(i)].pattern.led;
    ASSERT_LT(led, 40);
    EXPECT_LT(angleDeg(rig.leds[static_cast<std::size_t>(led)], reference[static_cast<std::size_t>(wanted[i])]), 25.0)
        << "shot " << i << " LED " << led;
    // No other rig LED is closer.
    for (std::size_t k = 0; k < rig.leds.size(); ++k)
      EXPECT_GE(angleDeg(rig.leds[k], reference[static_cast<std::size_t>(wanted[i])]) + 1e-9,
                angleDeg(rig.leds[static_cast<std::size_t>(led)], reference[static_cast<std::size_t>(wanted[i])]));
  }
  EXPECT_NE(p.shots[0].pattern.led, p.shots[1].pattern.led);
  EXPECT_NE(p.shots[1].pattern.led, p.shots[2].pattern.led);
}

TEST(ConfigProtocols, ARigTooSparseForLambertian3StillLoadsWithoutIt) {
  const RigConfig rig = parse(rigJson(json::array({{0, 1, 0}, {0, -1, 0}})));
  EXPECT_FALSE(rig.protocols.count("lambertian-3"));
  EXPECT_TRUE(rig.protocols.count("polarized-gradient-15"));
  // Naming it as the default then says so.
  json j = rigJson(json::array({{0, 1, 0}, {0, -1, 0}}));
  j["default_protocol"] = "lambertian-3";
  EXPECT_NE(errorOf(j).find("/etc/polarig/rig.json: default_protocol: names no known protocol"), std::string::npos)
      << errorOf(j);
  // A protocol naming two layout LEDs that land on one rig LED names both.
  j = rigJson(json::array({{0, 1, 0}, {0, -1, 0}}));
  j["protocols"] = json::array({{{"name", "two"},
                                 {"led_layout", {{"layout", "fibonacci"}, {"count", 156}}},
                                 {"shots", {{{"pattern", "point:0"}, {"polarization", "cross"}},
                                            {{"pattern", "point:1"}, {"polarization", "cross"}}}}}});
  const std::string e = errorOf(j);
  EXPECT_NE(e.find("protocols[0]: shots[1].pattern: point:1 and point:0 of the 156-LED Fibonacci sphere are both "
                   "nearest to LED 0"),
            std::string::npos)
      << e;
}

TEST(ConfigProtocols, APointTheRigLacksFailsAtLoadNamingFileAndField) {
  json j = rigJson({{"layout", "fibonacci"}, {"count", 100}});
  j["protocols"] = json::array({{{"name", "mine"}, {"shots", {{{"pattern", "point:120"}, {"polarization", "cross"}}}}}});
  const std::string e = errorOf(j);
  EXPECT_NE(e.find("/etc/polarig/rig.json: protocols[0]: shots[0].pattern: unknown light pattern \"point:120\": the "
                   "rig has 100 LEDs"),
            std::string::npos)
      << e;
}

TEST(ConfigStorage, ModesDefaultToOwnerAndGroupOnly) {
  const RigConfig rig = parse(rigJson({{"layout", "fibonacci"}, {"count", 156}}));
  EXPECT_EQ(rig.storage.file_mode, 0640u);
  EXPECT_EQ(rig.storage.dir_mode, 0750u);
  EXPECT_EQ(rig.storage.group, static_cast<gid_t>(-1));
  const RigConfig shared = parse(
      rigJson({{"layout", "fibonacci"}, {"count", 156}}, {{"file_mode", "0660"}, {"dir_mode", "2770"}, {"group", "0"}}));
  EXPECT_EQ(shared.storage.file_mode, 0660u);
  EXPECT_EQ(shared.storage.dir_mode, 02770u);
  EXPECT_EQ(shared.storage.group, 0u);
}

TEST(ConfigStorage, BadModesAndGroupsNameTheField) {
  const json leds = {{"layout", "fibonacci"}, {"count", 156}};
  const auto err = [&](const json& storage) { return errorOf(rigJson(leds, storage)); };
  EXPECT_NE(err({{"file_mode", "64x"}}).find("/etc/polarig/rig.json: storage.file_mode: must be an octal mode"),
            std::string::npos);
  EXPECT_NE(err({{"file_mode", 640}}).find("storage.file_mode: must be a string"), std::string::npos);
  EXPECT_NE(err({{"file_mode", "0400"}}).find("storage.file_mode: must give the owner at least 0600"),
            std::string::npos);
  EXPECT_NE(err({{"dir_mode", "0777"}}).find("storage.dir_mode: must not let every local user write"),
            std::string::npos);
  EXPECT_NE(err({{"dir_mode", "0600"}}).find("storage.dir_mode: must give the owner at least 0700"),
            std::string::npos);
  EXPECT_NE(err({{"group", "no-such-group-polarig"}}).find("storage.group: names no group on this system"),
            std::string::npos);
}

TEST(ConfigGeometry, PairsAreCameraIdsOfTheRigAndErrorsNameTheEntry) {
  const json leds = {{"layout", "fibonacci"}, {"count", 156}};
  json j = rigJson(leds);
  const json cal = {{"width", 64}, {"height", 48}, {"fx", 100}, {"fy", 100}};
  j["devices"].push_back({{"id", "cam1"}, {"kind", "camera"}, {"backend", "sim"}, {"calibration", cal}});
  EXPECT_TRUE(parse(j).geometry_pairs.empty());  // default: nearest by baseline
  // json::array: nlohmann reads {{"a", "b"}} as an object.
  const auto pair = [](const char* a, const char* b) { return json::array({a, b}); };
  j["reconstruction"]["geometry"]["pairs"] = json::array({pair("cam1", "cam0")});
  const RigConfig rig = parse(j);
  ASSERT_EQ(rig.geometry_pairs.size(), 1u);
  EXPECT_EQ(rig.geometry_pairs[0], (std::pair<std::string, std::string>{"cam1", "cam0"}));
  const auto err = [&](const json& pairs) {
    json k = j;
    k["reconstruction"]["geometry"]["pairs"] = pairs;
    return errorOf(k);
  };
  EXPECT_NE(err(json::array({pair("cam0", "cam1"), pair("cam0", "cam7")}))
                .find("/etc/polarig/rig.json: reconstruction.geometry.pairs[1]: names \"cam7\", which is not a camera "
                      "of this rig"),
            std::string::npos);
  EXPECT_NE(err(json::array({pair("cam0", "light")})).find("pairs[0]: names \"light\", which is not a camera"), std::string::npos);
  EXPECT_NE(err(json::array({pair("cam0", "cam0")})).find("pairs[0]: pairs camera cam0 with itself"), std::string::npos);
  EXPECT_NE(err(json::array({pair("cam0", "cam1"), pair("cam1", "cam0")})).find("pairs[1]: pairs cam1 and cam0 a second time"),
            std::string::npos);
  EXPECT_NE(err(json::array({json::array({"cam0"})})).find("pairs[0]: must be [reference, other]: two camera ids"), std::string::npos);
  EXPECT_NE(err(json("cam0,cam1")).find("reconstruction.geometry.pairs: must be a list"), std::string::npos);
  json k = j;
  k["reconstruction"]["geometry"]["pair"] = json::array();
  EXPECT_NE(errorOf(k).find("reconstruction.geometry"), std::string::npos) << errorOf(k);
}

TEST(ConfigServer, IoNiceIsANiceValue) {
  const json leds = {{"layout", "fibonacci"}, {"count", 156}};
  EXPECT_EQ(parse(rigJson(leds)).server.io_nice, 0) << "unchanged unless asked";
  json j = rigJson(leds);
  j["server"] = {{"io_nice", -5}};
  EXPECT_EQ(parse(j).server.io_nice, -5);
  for (int bad : {-21, 20}) {
    j["server"] = {{"io_nice", bad}};
    EXPECT_NE(errorOf(j).find("server.io_nice"), std::string::npos) << bad << ": " << errorOf(j);
  }
}

TEST(ConfigServer, ListenAddressesAndTheTokensFile) {
  const json leds = {{"layout", "fibonacci"}, {"count", 156}};
  json j = rigJson(leds);
  j["server"] = {{"tcp", "7610"}, {"http", "[::1]:7611"}, {"console_dir", "console"}, {"login_timeout_s", 2.5},
                 {"max_connections", 8}};
  j["auth"] = {{"tokens_file", "tokens"}};
  const RigConfig cfg = parse(j);
  ASSERT_TRUE(cfg.server.tcp && cfg.server.http);
  EXPECT_EQ(cfg.server.tcp->host, "127.0.0.1");  // a bare port stays on this machine
  EXPECT_EQ(cfg.server.tcp->port, 7610);
  EXPECT_EQ(cfg.server.tcp->field, "server.tcp");
  EXPECT_EQ(cfg.server.http->host, "::1");
  EXPECT_EQ(cfg.server.http->port, 7611);
  EXPECT_EQ(cfg.server.console_dir, "/etc/polarig/console");
  EXPECT_EQ(cfg.auth.tokens_file, "/etc/polarig/tokens");
  EXPECT_DOUBLE_EQ(cfg.server.login_timeout_s, 2.5);
  EXPECT_EQ(cfg.server.max_connections, 8u);
  EXPECT_FALSE(parse(rigJson(leds)).server.tcp) << "off by default";

  EXPECT_EQ(parseListenAddress(":7611", "f", "server.http").host, "0.0.0.0");  // every interface, said explicitly
  EXPECT_EQ(parseListenAddress("localhost:1", "f", "server.http").host, "127.0.0.1");
  EXPECT_EQ(parseListenAddress("10.0.0.5:0", "f", "server.http").port, 0);
  for (const char* bad : {"example.org:80", "127.0.0.1", "127.0.0.1:", "127.0.0.1:99999", "127.0.0.1:80x", "::1:80",
                          "[::1]", "[nonsense]:80", "1.2.3:80"}) {
    json b = rigJson(leds);
    b["server"] = {{"http", bad}};
    const std::string e = errorOf(b);
    EXPECT_NE(e.find("/etc/polarig/rig.json: server.http:"), std::string::npos) << bad << ": " << e;
  }
  json unknown = rigJson(leds);
  unknown["auth"] = {{"token_file", "x"}};
  EXPECT_NE(errorOf(unknown).find("auth.token_file: is not a known field"), std::string::npos);
}

}  // namespace
}  // namespace polarig::config

namespace polarig::config {
namespace {

TEST(ConfigLinks, DefaultsAndOverridesAndBoundsNameTheField) {
  json j = rigJson({{"layout", "fibonacci"}, {"count", 156}});
  const RigConfig plain = parse(j);
  EXPECT_EQ(plain.links.poll_ns, 100 * kMillisecond);
  EXPECT_EQ(plain.links.first_retry_ns, 250 * kMillisecond);
  EXPECT_EQ(plain.links.max_retry_ns, 4 * kSecond);
  j["links"] = {{"poll_ms", 50}, {"first_retry_ms", 1000}, {"max_retry_ms", 30000}};
  const RigConfig set = parse(j);
  EXPECT_EQ(set.links.poll_ns, 50 * kMillisecond);
  EXPECT_EQ(set.links.first_retry_ns, kSecond);
  EXPECT_EQ(set.links.max_retry_ns, 30 * kSecond);
  j["links"] = {{"first_retry_ms", 5000}, {"max_retry_ms", 1000}};
  EXPECT_NE(errorOf(j).find("links.max_retry_ms: must be at least first_retry_ms"), std::string::npos) << errorOf(j);
  j["links"] = {{"poll_ms", 0}};
  EXPECT_NE(errorOf(j).find("links.poll_ms"), std::string::npos) << errorOf(j);
  j["links"] = {{"poll_s", 1}};
  EXPECT_NE(errorOf(j).find("links.poll_s"), std::string::npos) << errorOf(j);
}

}  // namespace
}  // namespace polarig::config
