// The daemon on the simulated rig, driven over its real socket: takes,
// retakes, the queue, pause, abort, shutdown and restart.
#include <opencv2/imgcodecs.hpp>

#include "daemon_fixture.h"

namespace polarig::simtest {
namespace {

class CaptureTest : public DaemonTest {
 protected:
  json openSession(Conn& c, const std::string& subject = "emily") {
    return c.ok("session.open", {{"subject", subject}, {"operator", "test"}});
  }
  json waitTake(Conn& c, const std::string& take_id, double timeout_s = 30) {
    return c.ok("capture.wait", {{"take_id", take_id}, {"timeout_s", timeout_s}},
                static_cast<int>(timeout_s * 1000) + 5000);
  }
  // Every frame the manifest names exists with the size it says.
  void expectFramesOnDisk(const fs::path& take_dir) {
    const json m = readJson(take_dir / "take.json");
    for (const auto& shot : m.at("shots"))
      for (const auto& f : shot.at("frames")) {
        const fs::path file = take_dir / f.at("file").get<std::string>();
        ASSERT_TRUE(fs::exists(file)) << file;
        EXPECT_EQ(fs::file_size(file), f.at("bytes").get<std::uint64_t>()) << file;
      }
    for (const auto& p : listTree(take_dir))
      EXPECT_EQ(p.find(".tmp"), std::string::npos) << "temporary file left behind: " << p;
  }
};

TEST_F(CaptureTest, FullFifteenShotTakeLandsOnDiskWithTimingAndTruth) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"take.", "shot."}}});
  const json info = c.ok("rig.info");
  EXPECT_EQ(info.at("api"), 1);
  EXPECT_TRUE(info.at("sim").get<bool>());
  openSession(c);
  const json started = c.ok("capture.start", {{"expression", "neutral"}});
  const std::string take_id = started.at("take_id");
  EXPECT_EQ(take_id, "001-neutral");
  const json done = waitTake(c, take_id);
  ASSERT_EQ(done.at("status"), "complete") << done.dump();
  EXPECT_EQ(done.at("shots"), 15);
  const fs::path take_dir = done.at("path").get<std::string>();
  ASSERT_TRUE(take_dir.is_absolute());

  const json m = readJson(take_dir / "take.json");
  EXPECT_EQ(m.at("format"), "polarig.take/1");
  EXPECT_EQ(m.at("status"), "complete");
  EXPECT_EQ(m.at("expression"), "neutral");
  EXPECT_EQ(m.at("subject"), "emily");
  EXPECT_EQ(m.at("protocol").at("name"), "polarized-gradient-15");
  EXPECT_EQ(m.at("leds").size(), 156u);
  ASSERT_EQ(m.at("cameras").size(), 2u);
  ASSERT_EQ(m.at("shots").size(), 15u);
  std::set<int> indices;
  for (const auto& shot : m.at("shots")) {
    const int index = shot.at("index").get<int>();
    indices.insert(index);
    EXPECT_TRUE(shot.contains("trigger_time_ns"));
    ASSERT_EQ(shot.at("frames").size(), 2u);
    // frames/<camera>/<II>_<pattern token>_<polarization>.pgm (SESSION_FORMAT.md)
    std::string token = shot.at("pattern").get<std::string>();
    if (token.size() == 2) token[1] = token[1] == '+' ? 'p' : 'm';
    char stem[64];
    std::snprintf(stem, sizeof stem, "%02d_%s_%s.pgm", index, token.c_str(),
                  shot.at("polarization").get<std::string>().c_str());
    for (const auto& f : shot.at("frames")) {
      EXPECT_TRUE(f.contains("timestamp_ns"));
      EXPECT_EQ(f.at("file").get<std::string>(), "frames/" + f.at("camera").get<std::string>() + "/" + stem);
    }
  }
  EXPECT_EQ(indices.size(), 15u);
  expectFramesOnDisk(take_dir);

  // Frames are 16-bit mono images of the camera's size, readable by OpenCV.
  const std::string first = m.at("shots")[1].at("frames")[0].at("file");
  const cv::Mat img = cv::imread((take_dir / first).string(), cv::IMREAD_UNCHANGED);
  ASSERT_FALSE(img.empty()) << first;
  EXPECT_EQ(img.type(), CV_16UC1);
  EXPECT_EQ(img.cols, m.at("cameras")[0].at("width").get<int>());
  EXPECT_EQ(img.rows, m.at("cameras")[0].at("height").get<int>());

  for (const char* cam : {"cam0", "cam1"})
    for (const char* f : {"normal.exr", "albedo_diffuse.exr", "albedo_specular.exr", "mask.png",
                          "position.exr", "depth.exr", "camera.json"})
      EXPECT_TRUE(fs::exists(take_dir / "truth" / cam / f)) << cam << "/" << f;
  // The embedded rig's lenses distort; take.json carries the coefficients.
  for (const auto& cam : m.at("cameras")) {
    ASSERT_TRUE(cam.contains("distortion")) << cam.dump();
    EXPECT_EQ(cam.at("distortion").size(), 5u);
  }

  // 15 shot.completed events for this take, each naming absolute files.
  int shots = 0;
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(5);
  std::vector<json> events = c.seen();
  while (std::chrono::steady_clock::now() < deadline) {
    auto e = c.client().nextEvent(milliseconds(200));
    if (!e.ok()) break;
    events.push_back(e.params);
  }
  std::uint64_t last_seq = 0;
  for (const auto& e : events) {
    EXPECT_GT(e.at("seq").get<std::uint64_t>(), last_seq);
    last_seq = e.at("seq");
    if (e.at("type") == "shot.completed" && e.at("take_id") == take_id) {
      ++shots;
      for (const auto& f : e.at("frames")) EXPECT_TRUE(fs::path(f.at("file").get<std::string>()).is_absolute());
    }
  }
  EXPECT_EQ(shots, 15);

  const json status = c.ok("rig.status");
  EXPECT_EQ(status.at("state"), "idle");
  EXPECT_EQ(status.at("counters").at("takes_complete"), 1);
  EXPECT_EQ(status.at("counters").at("frames_written"), 30);
  // A frame late under load (ctest -j2 on 2 cores) is dropped and its shot
  // re-shot: the take is still complete. What must hold is the accounting:
  // no drop without a re-shoot, at most one drop per camera per re-shoot.
  const auto retaken = m.at("timing").at("shots_retaken").get<std::uint64_t>();
  const auto dropped = status.at("counters").at("frames_dropped").get<std::uint64_t>();
  EXPECT_EQ(status.at("counters").at("shots_retaken").get<std::uint64_t>(), retaken);
  if (retaken == 0)
    EXPECT_EQ(dropped, 0u);
  else
    EXPECT_LE(dropped, 2 * retaken);
}

TEST_F(CaptureTest, EveryCompleteTakeIsReconstructedInTheBackground) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"reconstruction."}}});
  openSession(c);
  const std::string id = c.ok("capture.start", {{"expression", "neutral"}}).at("take_id");
  const json r = waitTake(c, id);
  ASSERT_EQ(r.at("status"), "complete");
  const json e = c.waitEvent("reconstruction.completed", 120000);
  ASSERT_FALSE(e.is_null());
  EXPECT_EQ(e.at("take_id"), id);
  for (const char* cam : {"cam0", "cam1"}) {
    const fs::path dir = fs::path(r.at("path").get<std::string>()) / "recon" / cam;
    for (const char* f : {"normal_diffuse.exr", "normal_specular.exr", "albedo_diffuse.exr",
                          "albedo_specular.exr", "mask.png", "recon.json"})
      EXPECT_TRUE(fs::exists(dir / f)) << dir / f;
  }
  EXPECT_TRUE(e.at("metrics").contains("retake_advised"));
  // The verdict is the take's qc now, in capture.wait and in take.json.
  const json again = c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 5}});
  EXPECT_EQ(again.at("qc").at("state"), "done") << again.dump();
  EXPECT_EQ(again.at("qc").at("retake_advised"), false) << again.dump();
  EXPECT_GT(again.at("qc").at("cameras").at("cam0").at("valid_fraction").get<double>(), 0.1);
  const json manifest = readJson(fs::path(r.at("path").get<std::string>()) / "take.json");
  EXPECT_EQ(manifest.at("qc"), again.at("qc"));
  const json st = c.ok("rig.status");
  EXPECT_EQ(st.at("counters").at("reconstructions_completed"), 1);
}

TEST_F(CaptureTest, RetakeMakesANewTakeOfTheSameExpression) {
  Conn c(daemon_->socket());
  openSession(c);
  const std::string a = c.ok("capture.start", {{"expression", "smile"}}).at("take_id");
  EXPECT_EQ(waitTake(c, a).at("status"), "complete");
  const std::string b = c.ok("capture.start", {{"expression", "smile"}, {"protocol", "polarized-gradient-8"}}).at("take_id");
  EXPECT_NE(a, b);
  EXPECT_EQ(b, "002-smile");
  const json r = waitTake(c, b);
  EXPECT_EQ(r.at("status"), "complete");
  EXPECT_EQ(r.at("shots"), 8);
  const json session = c.ok("session.get");
  ASSERT_EQ(session.at("takes").size(), 2u);
  for (const auto& t : session.at("takes")) {
    const fs::path p = t.at("path").get<std::string>();
    EXPECT_TRUE(p.is_absolute()) << p;  // every path in a result is absolute
    EXPECT_TRUE(fs::exists(p / "take.json")) << p;
  }
  const json closed = c.ok("session.close");
  EXPECT_EQ(closed.at("takes"), 2);
  const json list = c.ok("session.list", {{"subject", "emily"}});
  ASSERT_EQ(list.at("sessions").size(), 1u);
  EXPECT_TRUE(list.at("sessions")[0].at("closed").get<bool>());
}

TEST_F(CaptureTest, StartWhileBusyIsRefusedAndWaitTimesOut) {
  Conn c(daemon_->socket());
  openSession(c);
  const std::string a = c.ok("capture.start", {{"expression", "smile"}}).at("take_id");
  const json busy = c.err("capture.start", {{"expression", "frown"}});
  EXPECT_EQ(busy.at("code"), -32001);
  EXPECT_EQ(busy.at("data").at("reason"), "busy");
  const json t = c.err("capture.wait", {{"take_id", a}, {"timeout_s", 0}});
  EXPECT_EQ(t.at("code"), -32001);
  EXPECT_EQ(t.at("data").at("reason"), "timeout");
  EXPECT_EQ(waitTake(c, a).at("status"), "complete");
  EXPECT_EQ(c.err("capture.wait", {{"take_id", "999-nope"}}).at("code"), -32003);
}

TEST_F(CaptureTest, QueueWithHoldItemWaitsForContinue) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"queue.", "take.", "state."}}});
  openSession(c);
  const json added = c.ok("queue.add", {{"items", {{{"expression", "neutral"}},
                                                    {{"expression", "smile"}, {"hold", true}, {"prompt", "Big smile, eyes open"}}}}});
  ASSERT_EQ(added.at("items").size(), 2u);
  c.ok("queue.start");
  const json first = c.waitEvent("take.completed", 30000);
  EXPECT_EQ(first.value("take_id", ""), "001-neutral");
  const json hold = c.waitEvent("queue.holding", 10000);
  EXPECT_EQ(hold.value("prompt", ""), "Big smile, eyes open");
  EXPECT_EQ(c.ok("rig.status").at("state"), "holding");
  // Holding: nothing starts by itself.
  std::this_thread::sleep_for(milliseconds(300));
  EXPECT_EQ(c.ok("rig.status").at("state"), "holding");
  const json cont = c.ok("queue.continue");
  const std::string second = cont.at("take_id");
  EXPECT_EQ(waitTake(c, second).at("status"), "complete");
  const json q = c.ok("queue.list");
  EXPECT_TRUE(q.at("items").empty());
  EXPECT_EQ(c.err("queue.continue").at("data").at("reason"), "not_holding");
}

TEST_F(CaptureTest, BadQueueItemAddsNothing) {
  Conn c(daemon_->socket());
  openSession(c);
  const json e = c.err("queue.add", {{"items", {{{"expression", "ok"}}, {{"expression", "../etc"}}}}});
  EXPECT_EQ(e.at("code"), -32602);
  EXPECT_EQ(e.at("data").at("reason"), "invalid_name");
  EXPECT_EQ(e.at("data").at("field"), "items[1].expression");
  EXPECT_TRUE(c.ok("queue.list").at("items").empty());
  const json p = c.err("queue.add", {{"items", {{{"expression", "ok"}, {"protocol", "nope"}}}}});
  EXPECT_EQ(p.at("data").at("reason"), "unknown_protocol");
  EXPECT_TRUE(c.ok("queue.list").at("items").empty());
}

TEST_F(CaptureTest, DeferredPauseStopsAfterTheTakeAndResumeContinues) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"take."}}});
  openSession(c);
  c.ok("queue.add", {{"items", {{{"expression", "one"}}, {{"expression", "two"}}}}});
  c.ok("queue.start");
  c.waitEvent("take.started", 10000);
  c.ok("capture.pause", {{"mode", "deferred"}});
  const json first = c.waitEvent("take.completed", 30000);
  EXPECT_EQ(first.value("take_id", ""), "001-one");
  std::this_thread::sleep_for(milliseconds(300));
  const json st = c.ok("rig.status");
  EXPECT_EQ(st.at("state"), "paused");
  EXPECT_EQ(st.at("counters").at("takes_complete"), 1);
  c.ok("capture.resume");
  const json second = c.waitEvent("take.completed", 30000);
  EXPECT_EQ(second.value("take_id", ""), "002-two");
  EXPECT_EQ(c.err("capture.resume").at("data").at("reason"), "not_paused");
}

TEST_F(CaptureTest, ImmediatePauseInterruptsAndResumeRetakesFromTheFirstShot) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"take.", "shot."}}});
  openSession(c);
  const std::string a = c.ok("capture.start", {{"expression", "blink"}}).at("take_id");
  c.waitEvent("shot.completed", 10000);
  c.ok("capture.pause", {{"mode", "immediate"}});
  const json r = waitTake(c, a);
  EXPECT_EQ(r.at("status"), "interrupted");
  EXPECT_LT(r.at("shots").get<int>(), 15);
  expectFramesOnDisk(r.at("path").get<std::string>());
  EXPECT_EQ(readJson(fs::path(r.at("path").get<std::string>()) / "take.json").at("status"), "interrupted");
  EXPECT_EQ(c.ok("rig.status").at("state"), "paused");
  const json resumed = c.ok("capture.resume");
  const std::string b = resumed.at("retake").at("take_id");
  EXPECT_EQ(b, "002-blink");
  const json rb = waitTake(c, b);
  EXPECT_EQ(rb.at("status"), "complete");
  EXPECT_EQ(rb.at("shots"), 15);
}

TEST_F(CaptureTest, ResumeRightAfterAnImmediatePauseRetakesOnce) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"shot.completed", "take.started"}}});
  openSession(c);
  const std::string a = c.ok("capture.start", {{"expression", "quick"}}).at("take_id");
  c.waitEvent("shot.completed", 10000);
  c.ok("capture.pause", {{"mode", "immediate"}});
  c.ok("capture.resume");  // while the interrupted take may still be saving
  EXPECT_EQ(waitTake(c, a).at("status"), "interrupted");
  c.waitEvent("take.started", 10000, [](const json& e) { return e.value("take_id", "") == "002-quick"; });
  const json b = waitTake(c, "002-quick");
  EXPECT_EQ(b.at("status"), "complete");
  std::this_thread::sleep_for(milliseconds(300));
  const json st = c.ok("rig.status");
  EXPECT_EQ(st.at("state"), "idle");
  EXPECT_EQ(c.ok("session.get").at("takes").size(), 2u);  // no stray third take
}

TEST_F(CaptureTest, AbortKeepsEveryWrittenFrameAndStopsTheQueue) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"shot."}}});
  openSession(c);
  c.ok("queue.add", {{"items", {{{"expression", "one"}}, {{"expression", "two"}}}}});
  c.ok("queue.start");
  c.waitEvent("shot.completed", 10000);
  c.ok("capture.abort");
  const json r = waitTake(c, "001-one");
  EXPECT_EQ(r.at("status"), "aborted");
  expectFramesOnDisk(r.at("path").get<std::string>());
  const json m = readJson(fs::path(r.at("path").get<std::string>()) / "take.json");
  EXPECT_GE(m.at("shots").size(), 1u);
  std::this_thread::sleep_for(milliseconds(300));
  const json st = c.ok("rig.status");
  EXPECT_EQ(st.at("state"), "idle");
  EXPECT_FALSE(st.at("queue").at("running").get<bool>());
  EXPECT_EQ(c.ok("queue.list").at("items").size(), 1u);  // "two" is still queued
  EXPECT_EQ(c.err("capture.abort").at("data").at("reason"), "not_running");
}

TEST_F(CaptureTest, SigtermMidTakeEndsItInterruptedAndRestartKeepsIt) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"shot."}}});
  const json s = openSession(c);
  c.ok("capture.start", {{"expression", "talk"}});
  c.waitEvent("shot.completed", 10000);
  EXPECT_EQ(daemon_->stop(SIGTERM), 0) << daemon_->logText();
  const fs::path take_dir = fs::path(s.at("path").get<std::string>()) / "takes" / "001-talk";
  const json m = readJson(take_dir / "take.json");
  EXPECT_EQ(m.at("status"), "interrupted");
  expectFramesOnDisk(take_dir);
  daemon_->start();
  Conn c2(daemon_->socket());
  EXPECT_EQ(c2.ok("session.list").at("sessions").size(), 1u);
}

// SIGTERM right after a complete take, while its reconstruction runs: the
// daemon stops promptly (the reconstruction is cancelled at its next step,
// not waited for at SCHED_IDLE), exits 0, and leaves recon/ whole or absent
// with the verdict in take.json: done, or skipped because of the shutdown.
TEST_F(CaptureTest, SigtermDuringReconstructionStopsPromptlyAndLosesNothing) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"take."}}});
  const json s = openSession(c);
  c.ok("capture.start", {{"expression", "smile"}});
  ASSERT_FALSE(c.waitEvent("take.completed", 20000).is_null());
  const auto t0 = std::chrono::steady_clock::now();
  EXPECT_EQ(daemon_->stop(SIGTERM), 0) << daemon_->logText();
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(10));
  const fs::path take_dir = fs::path(s.at("path").get<std::string>()) / "takes" / "001-smile";
  const json m = readJson(take_dir / "take.json");
  EXPECT_EQ(m.at("status"), "complete");
  const std::string state = m.at("qc").value("state", "");
  EXPECT_TRUE(state == "done" || state == "skipped") << m.at("qc").dump();
  if (state == "skipped") {
    EXPECT_EQ(m.at("qc").at("reason"), "shutdown");
  }
  if (fs::exists(take_dir / "recon")) {
    for (const auto& e : fs::directory_iterator(take_dir / "recon")) {
      EXPECT_EQ(e.path().filename().string().find(".tmp"), std::string::npos) << e.path();
    }
  }
  daemon_->start();  // the fixture's teardown expects a running daemon
}

TEST_F(CaptureTest, KilledDaemonsTakeIsMarkedInterruptedOnRestart) {
  Conn c(daemon_->socket());
  c.ok("events.subscribe", {{"topics", {"shot."}}});
  const json s = openSession(c);
  c.ok("capture.start", {{"expression", "talk"}});
  c.waitEvent("shot.completed", 10000);
  daemon_->stop(SIGKILL);
  const fs::path take_dir = fs::path(s.at("path").get<std::string>()) / "takes" / "001-talk";
  EXPECT_EQ(readJson(take_dir / "take.json").at("status"), "capturing");
  daemon_->start();
  EXPECT_EQ(readJson(take_dir / "take.json").at("status"), "interrupted");
  expectFramesOnDisk(take_dir);
  Conn c2(daemon_->socket());
  const json w = c2.ok("capture.wait", {{"take_id", "001-talk"}});
  EXPECT_EQ(w.at("status"), "interrupted");
}

TEST_F(CaptureTest, LockGuardsMutatingMethodsOnly) {
  Conn owner(daemon_->socket());
  Conn other(daemon_->socket());
  const std::string key = owner.ok("lock.acquire", {{"owner", "console"}}).at("lock_key");
  const json e = other.err("session.open", {{"subject", "emily"}});
  EXPECT_EQ(e.at("code"), -32004);
  EXPECT_EQ(e.at("data").at("reason"), "locked");
  other.ok("rig.status");
  other.ok("session.list");
  EXPECT_EQ(other.err("lock.acquire", {{"owner", "intruder"}}).at("code"), -32004);
  // The key works from any connection: the lock outlives the one that took it.
  other.ok("session.open", {{"subject", "emily"}, {"lock_key", key}});
  EXPECT_EQ(other.err("lock.release", {{"lock_key", "wrong"}}).at("code"), -32004);
  other.ok("lock.release", {{"lock_key", key}});
  other.ok("session.close");
}

// devices.probe on the simulated rig: every device expected is there (sim),
// nothing differs, and each hardware kind has its (here empty) list.
TEST_F(CaptureTest, DevicesProbeComparesTheRigWithWhatAnswers) {
  Conn c(daemon_->socket());
  const json p = c.ok("devices.probe", json::object(), 20000);
  for (const char* kind : {"gige", "usb3vision", "v4l2", "gpio", "ftdi"})
    EXPECT_TRUE(p.at("found").at(kind).is_array()) << kind;
  ASSERT_EQ(p.at("expected").size(), 5u) << p.dump();
  for (const json& d : p.at("expected")) EXPECT_TRUE(d.at("found").get<bool>()) << d.dump();
  EXPECT_TRUE(p.at("differences").empty()) << p.dump();
  EXPECT_FALSE(p.at("backends_built").empty());
  const auto bad = c.call("devices.probe", {{"deep", true}});
  EXPECT_EQ(bad.error.code, -32602);
}

TEST_F(CaptureTest, DevicesListAndManualControl) {
  Conn c(daemon_->socket());
  const json d = c.ok("devices.list");
  ASSERT_EQ(d.at("devices").size(), 5u);
  for (const auto& dev : d.at("devices")) {
    EXPECT_EQ(dev.at("state"), "ok");
    EXPECT_EQ(dev.at("backend"), "sim");
  }
  c.ok("devices.set", {{"id", "leds"}, {"pattern", "full"}});
  c.ok("devices.set", {{"id", "polarizer"}, {"state", "parallel"}});
  EXPECT_EQ(c.err("devices.set", {{"id", "leds"}, {"pattern", "w+"}}).at("code"), -32602);
  EXPECT_EQ(c.err("devices.set", {{"id", "nope"}, {"pattern", "full"}}).at("code"), -32003);
  // A take now starts in parallel, the state the polarizer is in.
  c.ok("session.open", {{"subject", "emily"}});
  const json r = waitTake(c, c.ok("capture.start", {{"expression", "a"}}).at("take_id"));
  const json m = readJson(fs::path(r.at("path").get<std::string>()) / "take.json");
  EXPECT_EQ(m.at("shots")[0].at("polarization"), "parallel");
}

}  // namespace
}  // namespace polarig::simtest

namespace polarig::simtest {
namespace {

// A calibration take on the embedded rig: the board is recorded in take.json,
// every camera's truth says which board pose each of its pulses showed, and
// with no re-shoot shot k shows pose k.
TEST_F(CaptureTest, CharucoCalibrationTakeRecordsTheBoardAndItsPoses) {
  Conn c(daemon_->socket());
  c.ok("session.open", {{"subject", "board"}, {"operator", "test"}});
  const json started = c.ok("capture.start", {{"expression", "calib"}, {"protocol", "charuco-calibration"}});
  const json done = c.ok("capture.wait", {{"take_id", started.at("take_id")}, {"timeout_s", 60}}, 65000);
  ASSERT_EQ(done.at("status"), "complete") << done.dump();
  const fs::path take = done.at("path").get<std::string>();
  const json m = readJson(take / "take.json");
  ASSERT_TRUE(m.contains("board")) << m.dump();
  EXPECT_EQ(m.at("board").at("type"), "charuco");
  EXPECT_EQ(m.at("board").at("squares_y").get<int>() % 2, 1);
  ASSERT_EQ(m.at("shots").size(), 20u);
  // Not queued for maps (it has no gradients): calibrate solves it.
  EXPECT_EQ(done.at("qc"), (json{{"state", "skipped"}, {"reason", "calibration_take"}})) << done.dump();
  EXPECT_EQ(m.at("qc"), done.at("qc"));
  for (const char* cam : {"cam0", "cam1"}) {
    const json truth = readJson(take / "truth" / cam / "board.json");
    // One pulse per shot fired: a re-shoot (a frame late under ctest -j2)
    // is one more pulse, and the simulated operator has moved the board on.
    const auto retaken = m.at("timing").at("shots_retaken").get<std::size_t>();
    ASSERT_EQ(truth.at("pulses").size(), 20u + retaken) << cam;
    ASSERT_EQ(truth.at("poses").size(), 20u) << cam;
    for (const auto& shot : m.at("shots")) {
      const auto t = shot.at("trigger_time_ns").get<std::int64_t>();
      bool found = false;
      for (const auto& p : truth.at("pulses"))
        if (p.at("trigger_time_ns").get<std::int64_t>() == t) {
          if (retaken == 0) {
            EXPECT_EQ(p.at("pose").get<int>(), shot.at("index").get<int>()) << cam;
          }
          found = true;
        }
      EXPECT_TRUE(found) << cam << " has no pulse at shot " << shot.at("index");
    }
    EXPECT_TRUE(fs::exists(take / "truth" / cam / "camera.json"));
    EXPECT_FALSE(fs::exists(take / "truth" / cam / "normal.exr")) << "no head in a calibration take";
  }
}

}  // namespace
}  // namespace polarig::simtest
