// End to end against the simulator: the real polarigd on the embedded sim
// rig (two cameras 10 degrees off the front) captures each shipped protocol,
// reconstructTake builds the maps, and they are scored against truth/<camera>/.
// Issue 3's targets: mean angular error <= 1.0 degree for diffuse and for
// specular normals over truth mask ∩ valid mask; diffuse albedo proportional
// to the truth within 2 % (coefficient of variation of the ratio).
//
// With the library's default normal filters (a Gaussian on the normal vectors
// only, its width chosen per take and per map from the noise model; albedo
// unfiltered) the targets are met and asserted for polarized-gradient-15 and
// lambertian-3, and for the diffuse normals of polarized-gradient-8. The
// 8-shot specular normals keep a regression guard (about 1.2 degrees at fixed
// widths: one-sided gradients carry 3-4.6x the variance); issue 11 replaced
// the fixed target by the rule "within 1.1x of the best fixed width", which
// tests/unit/reconstruction/adaptive_filter_test.cpp asserts.
// docs/reconstruction.md has the numbers.
#include <gtest/gtest.h>

#include "../../sim/daemon_fixture.h"
#include "sphere.h"

namespace polarig::recontest {
namespace {

using simtest::Conn;
using simtest::Daemon;

class SimAccuracy : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    // POLARIG_RECON_TEST_CONFIG: another rig config (e.g. the sim without
    // noise, to tell model bias from noise); default: the embedded sim rig.
    std::vector<std::string> extra;
    if (const char* cfg = std::getenv("POLARIG_RECON_TEST_CONFIG")) extra = {"--config", cfg};
    startDaemon(extra);
  }
  static void startDaemon(const std::vector<std::string>& extra, std::vector<std::string> launcher = {}) {
    dir_ = new fs::path(simtest::makeTempDir());
    daemon_ = new Daemon(*dir_);
    daemon_->setLauncher(std::move(launcher));
    daemon_->start(extra);
    Conn c(daemon_->socket());
    c.ok("session.open", {{"subject", "emily"}, {"operator", "test"}});
  }
  static void TearDownTestSuite() {
    daemon_->stop();
    delete daemon_;
    fs::remove_all(*dir_);
    delete dir_;
  }

  static fs::path capture(const std::string& expression, const std::string& protocol) {
    Conn c(daemon_->socket());
    const json started = c.ok("capture.start", {{"expression", expression}, {"protocol", protocol}});
    const json done = c.ok("capture.wait", {{"take_id", started.at("take_id")}, {"timeout_s", 60}}, 65000);
    EXPECT_EQ(done.value("status", ""), "complete") << done.dump();
    return done.at("path").get<std::string>();
  }

  // The target kTargetDeg, or (where not met) measured + ~30 %.
  struct Limits {
    double diffuse_deg, specular_deg;
  };
  static constexpr double kTargetDeg = 1.0;
  static constexpr double kAlbedoCv = 0.02;  // met: this one is the target itself

  // `take_out`: where the take landed, for further checks.
  static void score(const std::string& protocol, bool specular, Limits limit, fs::path* take_out = nullptr) {
    const fs::path take = capture("acc-" + protocol, protocol);
    if (take_out) *take_out = take;
    reconstruction::ReconOptions opt;
    // POLARIG_RECON_TEST_SMOOTH: a pre-filter sigma in pixels, to measure what
    // denoising buys (the targets are checked on the default, 0).
    if (const char* sm = std::getenv("POLARIG_RECON_TEST_SMOOTH")) opt.smooth_sigma_px = std::atof(sm);
    if (const char* sd = std::getenv("POLARIG_RECON_TEST_SIGMA_D")) opt.diffuse_normal_sigma_px = std::atof(sd);
    if (const char* ss = std::getenv("POLARIG_RECON_TEST_SIGMA_S")) opt.specular_normal_sigma_px = std::atof(ss);
    auto r = reconstruction::reconstructTake(take, opt);
    ASSERT_TRUE(r.ok()) << r.error().message;
    for (const char* cam : {"cam0", "cam1"}) {
      const fs::path rd = take / "recon" / cam, td = take / "truth" / cam;
      const cv::Mat tn = readExr(td / "normal.exr"), ta = readExr(td / "albedo_diffuse.exr");
      const cv::Mat tm = cv::imread((td / "mask.png").string(), cv::IMREAD_UNCHANGED);
      const cv::Mat rm = cv::imread((rd / "mask.png").string(), cv::IMREAD_UNCHANGED);
      ASSERT_FALSE(tn.empty() || tm.empty() || rm.empty()) << take;
      const Score d = angularError(readExr(rd / "normal_diffuse.exr"), tn, rm, tm);
      const double cv = ratioCv(readExr(rd / "albedo_diffuse.exr"), ta, rm, tm);
      std::size_t truth_px = static_cast<std::size_t>(cv::countNonZero(tm));
      std::printf("%-22s %s: diffuse %.3f deg", protocol.c_str(), cam, d.mean_deg);
      if (specular) {
        const Score s = angularError(readExr(rd / "normal_specular.exr"), tn, rm, tm);
        std::printf(", specular %.3f deg (target %.1f%s)", s.mean_deg, kTargetDeg,
                    s.mean_deg <= kTargetDeg ? "" : ", not met");
        EXPECT_LE(s.mean_deg, limit.specular_deg) << protocol << " " << cam << " specular regressed";
      }
      std::printf(", diffuse target %.1f%s, albedo cv %.4f, scored %zu of %zu truth px, motion %s\n",
                  kTargetDeg, d.mean_deg <= kTargetDeg ? "" : " not met", cv, d.pixels, truth_px,
                  r.value().metrics["cameras"][cam]["motion"]["score"].dump().c_str());
      EXPECT_LE(d.mean_deg, limit.diffuse_deg) << protocol << " " << cam << " diffuse regressed";
      EXPECT_LE(cv, kAlbedoCv) << protocol << " " << cam << " albedo";
      // Point lights reach only part of the head; gradients light all of it.
      EXPECT_GT(d.pixels, truth_px / (specular ? 2 : 5)) << protocol << " " << cam;
    }
    EXPECT_FALSE(r.value().metrics["retake_advised"].get<bool>()) << r.value().metrics.dump();
  }

  static fs::path* dir_;
  static Daemon* daemon_;
};

fs::path* SimAccuracy::dir_ = nullptr;
Daemon* SimAccuracy::daemon_ = nullptr;

// Measured 0.57 / 0.85 deg (unfiltered: 1.61 / 3.62).
TEST_F(SimAccuracy, PolarizedGradient15) { score("polarized-gradient-15", true, {kTargetDeg, kTargetDeg}); }
// Measured 0.87 / 1.24 deg (unfiltered 2.82 / 6.21; no complement pairs: 3-4.6x
// the variance). Specular: regression guard, target not met.
TEST_F(SimAccuracy, PolarizedGradient8) { score("polarized-gradient-8", true, {kTargetDeg, 1.6}); }
// Measured 0.40 deg where all three lights reach (unfiltered 1.06).
TEST_F(SimAccuracy, Lambertian3) { score("lambertian-3", false, {kTargetDeg, 0.0}); }

// The same head through the real Modbus back ends: lights, polarizer and
// strobe go over Modbus TCP to the simulated controller polarigd hosts on its
// World (tests/sim/rig.modbus-stage.json, sim.peers), the light running the
// take as a hardware-sequenced table. The maps must be as good as the sim
// path's, and every stored shot must have read back its own table entry.
class ModbusStageAccuracy : public SimAccuracy {
 protected:
  static void SetUpTestSuite() { startDaemon({"--config", POLARIG_MODBUS_STAGE_CONFIG}); }
};

TEST_F(ModbusStageAccuracy, SequencedTableTakeReconstructsAndReadsBackEveryEntry) {
  fs::path take;
  score("polarized-gradient-15", true, {kTargetDeg, kTargetDeg}, &take);
  ASSERT_FALSE(take.empty());
  const json manifest = simtest::readJson(take / "take.json");
  // The table is in plan order, which is protocol order here (the polarizer
  // starts crossed, like the protocol's first shots).
  int checked = 0;
  for (const json& shot : manifest.at("shots")) {
    if (shot.value("superseded", false)) continue;
    ASSERT_TRUE(shot.contains("readback")) << shot.dump();
    EXPECT_EQ(shot.at("readback").at("light_entry"), shot.at("index")) << shot.dump();
    ++checked;
  }
  EXPECT_EQ(checked, 15);
}

// Every device through a real protocol: the stereo pair through Aravis over
// GigE Vision (line trigger) from simulated GigE Vision cameras, lights,
// polarizer and strobe over Modbus TCP, all hosted by polarigd on its World
// (tests/sim/rig.protocol-stage.json). The cameras need 127.0.0.2 and .3,
// which the host's lo does not carry: polarigd runs in a network namespace of
// its own (its socket is a file, reachable from here).
class ProtocolStageAccuracy : public SimAccuracy {
 protected:
  static bool namespaceAllowed() { return std::system("/usr/bin/unshare -n true >/dev/null 2>&1") == 0; }
  static void SetUpTestSuite() {
    if (!namespaceAllowed()) return;
    startDaemon({"--config", POLARIG_PROTOCOL_STAGE_CONFIG},
                {"/usr/bin/unshare", "-n", "--", "/bin/sh", "-c",
                 "ip link set lo up && ip addr add 127.0.0.2/8 dev lo && ip addr add 127.0.0.3/8 dev lo && "
                 "exec \"$0\" \"$@\""});
  }
  static void TearDownTestSuite() {
    if (daemon_) SimAccuracy::TearDownTestSuite();
    daemon_ = nullptr;
  }
  void SetUp() override {
    if (!daemon_) GTEST_SKIP() << "no network namespace here (unshare -n refused): needs CAP_SYS_ADMIN";
  }
};

TEST_F(ProtocolStageAccuracy, GigeAndModbusTakeReconstructsLikeTheSimPath) {
  fs::path take;
  score("polarized-gradient-15", true, {kTargetDeg, kTargetDeg}, &take);
  ASSERT_FALSE(take.empty());
  const json manifest = simtest::readJson(take / "take.json");
  // Both cameras really are aravis devices (not a sim fallback).
  Conn c(daemon_->socket());
  const json devices = c.ok("devices.list").at("devices");
  int aravis = 0;
  for (const json& d : devices) aravis += d.at("kind") == "camera" && d.at("backend") == "aravis";
  EXPECT_EQ(aravis, 2) << devices.dump();
  // devices.probe: every configured device answers; nothing differs.
  const json probe = c.ok("devices.probe", json::object(), 20000);
  EXPECT_TRUE(probe.at("differences").empty()) << probe.dump();
  for (const json& d : probe.at("expected")) EXPECT_TRUE(d.at("found").get<bool>()) << d.dump();
  for (const json& shot : manifest.at("shots")) {
    if (shot.value("superseded", false)) continue;
    EXPECT_EQ(shot.at("readback").at("light_entry"), shot.at("index"));
  }
}

}  // namespace
}  // namespace polarig::recontest
