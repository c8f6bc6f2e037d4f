// The aravis back end against a camera it did not write: Aravis's standalone
// arv-fake-gv-camera-0.8 (a separate process, its own test pattern), started
// here and killed at the end with a deadline; once clean, once dropping
// packets (-r, per thousand). Frames must arrive or be counted lost, the
// missing-packet and resend counters must move, nothing may crash or hang.
// Exit 77 (CTest skip) when the tool or a private network namespace is absent.
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <thread>

#include "gige_fixture.h"
#include "polarig/drivers/aravis/camera.h"
#include "private_loopback.h"

extern char** environ;

namespace polarig::aravistest {
namespace {

using namespace std::chrono_literals;

std::string findTool() {
  const char* path = std::getenv("PATH");
  std::string p = path ? path : "/usr/bin:/bin";
  std::size_t start = 0;
  while (start <= p.size()) {
    const std::size_t end = p.find(':', start);
    const std::string dir = p.substr(start, end == std::string::npos ? std::string::npos : end - start);
    const std::string f = dir + "/arv-fake-gv-camera-0.8";
    if (::access(f.c_str(), X_OK) == 0) return f;
    if (end == std::string::npos) break;
    start = end + 1;
  }
  return {};
}

// The outside peer as a child process; killed (TERM, then KILL after a
// deadline) when this goes out of scope.
class Peer {
 public:
  Peer(const std::string& tool, const std::string& address, const std::string& serial, int lost_per_thousand) {
    std::vector<std::string> args = {tool, "-i", address, "-s", serial};
    if (lost_per_thousand > 0) args.insert(args.end(), {"-r", std::to_string(lost_per_thousand)});
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    if (posix_spawn(&pid_, tool.c_str(), nullptr, nullptr, argv.data(), environ) != 0) pid_ = -1;
  }
  ~Peer() {
    if (pid_ <= 0) return;
    ::kill(pid_, SIGTERM);
    for (int i = 0; i < 100; ++i) {  // 1 s deadline, then KILL
      if (::waitpid(pid_, nullptr, WNOHANG) == pid_) return;
      std::this_thread::sleep_for(10ms);
    }
    ::kill(pid_, SIGKILL);
    ::waitpid(pid_, nullptr, 0);
  }
  bool started() const { return pid_ > 0; }

 private:
  pid_t pid_ = -1;
};

std::string g_tool;

drivers::CameraCalibration peerCalibration() {
  drivers::CameraCalibration c = frontalCalibration(512, 512);  // the tool's default image
  return c;
}

nlohmann::json peerParams(const std::string& address) {
  return {{"device", address},      {"trigger", "software"}, {"pixel_format", "Mono8"}, {"exposure_ms", 1},
          {"readout_ms", 0},        {"packet_size", 1400},   {"watchdog_ms", 200}};
}

// Opens with retries until the child process answers (it needs a moment).
AravisCam openPeer(const drivers::BackendRegistry& reg, const std::string& id, const nlohmann::json& params) {
  for (int i = 0; i < 40; ++i) {
    auto cfg = aravisConfig(id, params, peerCalibration());
    cfg.pool_frames = 32;  // the test holds every frame
    AravisCam a = makeAravisCamera(reg, cfg);
    if (!a.cam) return a;
    if (a.cam->open().ok()) return a;
    std::this_thread::sleep_for(50ms);
  }
  return makeAravisCamera(reg, aravisConfig(id, params, peerCalibration()));
}

struct PeerRun {
  int triggers = 0;
  std::size_t ok = 0, corrupt = 0;
  nlohmann::json counters;
  double median_ms = 0;
};

PeerRun triggerMany(drivers::Camera& cam, drivers::CameraBackend& backend, int n) {
  FrameCollector frames;
  PeerRun r;
  EXPECT_TRUE(cam.start(frames.sink()).ok());
  std::this_thread::sleep_for(150ms);
  auto* arv = dynamic_cast<drivers::aravis::AravisCamera*>(&backend);
  std::vector<double> lat;
  for (int i = 0; i < n; ++i) {
    auto t = arv->softwareTrigger();
    EXPECT_TRUE(t.ok()) << (t.ok() ? "" : t.error().message);
    ++r.triggers;
    // The tool polls for triggers at 25 Hz: allow one poll period plus the
    // 100 ms wait trap plus the frame retention before calling it lost.
    const std::size_t before = frames.size();
    if (frames.waitFor(before + 1, 400)) lat.push_back(nsToMs(SteadyClock::instance().now() - t.value()));
  }
  std::this_thread::sleep_for(400ms);  // late or incomplete ones finish or are given up
  cam.stop();
  for (auto& f : frames.take()) (f.status == drivers::FrameStatus::Ok ? r.ok : r.corrupt)++;
  r.counters = cam.describe().at("counters");
  std::sort(lat.begin(), lat.end());
  if (!lat.empty()) r.median_ms = lat[lat.size() / 2];
  return r;
}

TEST(OutsidePeer, CleanLinkEveryTriggerGivesAFrame) {
  drivers::BackendRegistry reg;
  drivers::registerAravisBackends(reg);
  Peer peer(g_tool, "127.0.0.41", "PEER1", 0);
  ASSERT_TRUE(peer.started());
  AravisCam a = openPeer(reg, "peer1", peerParams("127.0.0.41"));
  ASSERT_TRUE(a.cam && a.cam->state() == drivers::DeviceState::Ok) << "peer did not answer";
  EXPECT_EQ(a.backend->info().at("serial"), "PEER1");
  // No latch, but the trigger check at open finds the tool stamping frames
  // with the host's CLOCK_REALTIME, and measures its 25 Hz trigger poll.
  EXPECT_EQ(a.backend->info().at("timestamp").at("source"), "host_realtime") << a.backend->info().dump();
  const nlohmann::json check = a.backend->info().at("trigger").at("check");
  EXPECT_GE(check.at("frames").get<int>(), 6) << check.dump();
  EXPECT_GT(check.at("jitter_ms").get<double>(), 1.0) << "the tool services triggers every 40 ms: " << check.dump();
  std::printf("outside peer trigger check: %s\n", check.dump().c_str());
  const PeerRun r = triggerMany(*a.cam, *a.backend, 10);
  std::printf("outside peer, clean: %zu ok, %zu corrupt of %d; median trigger to frame %.1f ms; counters %s\n", r.ok,
              r.corrupt, r.triggers, r.median_ms, r.counters.dump().c_str());
  // Every trigger gives a frame. On a loaded 2-core machine the tool can be
  // descheduled mid-frame past the frame retention, so one may arrive
  // incomplete (Corrupt, counted) even with no loss injected; most must not.
  EXPECT_EQ(r.ok + r.corrupt, 10u) << r.counters.dump();
  EXPECT_GE(r.ok, 8u) << r.counters.dump();
  EXPECT_EQ(counter(r.counters, "stream_n_completed_buffers"), r.ok) << r.counters.dump();
  a.cam->close();
}

TEST(OutsidePeer, PacketLossIsRecoveredOrCounted) {
  drivers::BackendRegistry reg;
  drivers::registerAravisBackends(reg);
  // 2 per thousand GVSP packets dropped: about a third of the 188-packet
  // frames lose one; the tool does not answer resend requests.
  Peer peer(g_tool, "127.0.0.42", "PEER2", 2);
  ASSERT_TRUE(peer.started());
  AravisCam a = openPeer(reg, "peer2", peerParams("127.0.0.42"));
  ASSERT_TRUE(a.cam && a.cam->state() == drivers::DeviceState::Ok) << "peer did not answer";
  const TimeNs t0 = SteadyClock::instance().now();
  const PeerRun r = triggerMany(*a.cam, *a.backend, 20);
  const double secs = nsToMs(SteadyClock::instance().now() - t0) / 1000.0;
  std::printf("outside peer, 0.2%% packet loss: %zu ok, %zu corrupt of %d in %.1f s; counters %s\n", r.ok, r.corrupt,
              r.triggers, secs, r.counters.dump().c_str());
  const std::uint64_t lost_frames = counter(r.counters, "stream_n_failures") + counter(r.counters, "stream_n_timeouts") +
                                    counter(r.counters, "stream_n_missing_frames");
  // Every trigger is accounted for: a good frame, a corrupt one, or a loss
  // Aravis counted (the leader or trailer itself may be the lost packet).
  EXPECT_GE(r.ok + r.corrupt + lost_frames, static_cast<std::size_t>(r.triggers) - 1) << r.counters.dump();
  EXPECT_GT(r.ok, 0u);
  EXPECT_GT(counter(r.counters, "stream_n_missing_packets"), 0u) << r.counters.dump();
  EXPECT_GT(counter(r.counters, "stream_n_resend_requests"), 0u) << r.counters.dump();
  EXPECT_GT(r.corrupt + counter(r.counters, "frames_incomplete_missing_packets") +
                counter(r.counters, "frames_incomplete_timeout"),
            0u)
      << r.counters.dump();
  a.cam->close();
}

}  // namespace
}  // namespace polarig::aravistest

int main(int argc, char** argv) {
  polarig::aravistest::g_tool = polarig::aravistest::findTool();
  if (polarig::aravistest::g_tool.empty()) {
    std::printf("SKIP: arv-fake-gv-camera-0.8 not found on PATH (Debian package aravis-tools)\n");
    return 77;
  }
  const std::string why = polarig::aravistest::enterPrivateLoopback();
  if (!why.empty()) {
    std::printf("SKIP: no private network namespace for the peer's addresses: %s\n", why.c_str());
    return 77;
  }
  ::testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
