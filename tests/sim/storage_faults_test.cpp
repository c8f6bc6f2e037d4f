// A failing disk under a running daemon, through an LD_PRELOAD shim
// (storage_fault_shim.c) on polarigd: writes of frames that fail with ENOSPC,
// frame flushes that fail with EIO, and a file system that reports almost no
// free space. The take fails with the reason (-32006's disk_full or
// io_error), nothing stored before is lost, and the next take on the healthy
// disk completes in the same daemon.
#include <fstream>

#include "daemon_fixture.h"

namespace polarig::simtest {
namespace {

class StorageFaultTest : public ::testing::Test {
 protected:
  void SetUp() override {
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
    GTEST_SKIP() << "an LD_PRELOAD shim and a sanitizer runtime both want to come first";
#endif
    dir_ = makeTempDir();
    control_ = dir_ / "fault-control";
    daemon_ = std::make_unique<Daemon>(dir_);
    daemon_->setLauncher({"/usr/bin/env", "LD_PRELOAD=" STORAGE_FAULT_SHIM, "POLARIG_FAULT_PATH=/frames/",
                          "POLARIG_FAULT_CONTROL=" + control_.string()});
    daemon_->start();
  }
  void TearDown() override {
    if (!daemon_) return;
    EXPECT_EQ(daemon_->stop(), 0) << daemon_->logText();
    fs::remove_all(dir_);
  }
  void arm(const std::string& fault) { std::ofstream(control_) << fault << "\n"; }
  void disarm() { fs::remove(control_); }

  // A take that fails on the disk, then one that completes once it is healthy.
  void failingThenHealthy(const std::string& fault, const std::string& reason, const std::string& text) {
    Conn c(daemon_->socket());
    c.ok("session.open", {{"subject", "emily"}});
    c.ok("events.subscribe", {{"topics", {"storage.", "shot.", "take."}}});
    // One good take first: what is on disk must survive the failing one.
    const json first = c.ok("capture.start", {{"expression", "before"}});
    const json fr = c.ok("capture.wait", {{"take_id", first["take_id"]}, {"timeout_s", 120}}, 130000);
    ASSERT_EQ(fr["status"], "complete");
    const fs::path first_dir = fr["path"].get<std::string>();
    const json first_manifest = readJson(first_dir / "take.json");

    arm(fault);
    const json t = c.ok("capture.start", {{"expression", "smile"}});
    const json r = c.ok("capture.wait", {{"take_id", t["take_id"]}, {"timeout_s", 120}}, 130000);
    EXPECT_EQ(r["status"], "failed") << r.dump();
    EXPECT_EQ(r["error"]["reason"], reason) << r.dump();
    EXPECT_NE(r["error"].value("message", "").find(text), std::string::npos) << r.dump();
    const json ev = c.waitEvent("storage.error", 5000);
    EXPECT_EQ(ev.value("reason", ""), reason) << ev.dump();
    disarm();

    // take.json and session.json say what capture.wait said.
    const fs::path take = r["path"].get<std::string>();
    const json m = readJson(take / "take.json");
    EXPECT_EQ(m["status"], "failed");
    EXPECT_EQ(m["error"]["reason"], reason);
    EXPECT_EQ(m["storage_error"]["reason"], reason);
    EXPECT_TRUE(m["shots"].empty());
    EXPECT_FALSE(m["failed_shots"].empty());
    const json s = readJson(take.parent_path().parent_path() / "session.json");
    EXPECT_EQ(s["takes"][1]["status"], "failed");
    EXPECT_EQ(s["takes"][1]["error"]["reason"], reason);
    // No temporary or reserve left; no frame named that is not on disk.
    for (const auto& e : fs::recursive_directory_iterator(take)) {
      const std::string name = e.path().filename().string();
      EXPECT_TRUE(name.find(".tmp") == std::string::npos && name != ".manifest-reserve") << e.path();
    }
    for (const auto& fs_entry : m["failed_shots"])
      for (const auto& f : fs_entry["frames"]) EXPECT_TRUE(fs::exists(take / f["file"].get<std::string>()));
    // Nothing stored before was touched.
    EXPECT_EQ(readJson(first_dir / "take.json"), first_manifest);

    // The disk is healthy again: the same daemon completes the next take.
    const json t2 = c.ok("capture.start", {{"expression", "after"}});
    const json r2 = c.ok("capture.wait", {{"take_id", t2["take_id"]}, {"timeout_s", 120}}, 130000);
    EXPECT_EQ(r2["status"], "complete") << r2.dump();
    EXPECT_EQ(r2["shots"], t2["shots"]);
    c.ok("session.close");
  }

  fs::path dir_, control_;
  std::unique_ptr<Daemon> daemon_;
};

TEST_F(StorageFaultTest, AFullDiskFailsTheTakeAsDiskFullAndTheNextTakeCompletes) {
  failingThenHealthy("enospc", "disk_full", "No space left on device");
}

TEST_F(StorageFaultTest, AFlushThatFailsWithEioFailsTheTakeAsIoErrorAndTheNextTakeCompletes) {
  failingThenHealthy("eio", "io_error", "Input/output error");
}

TEST_F(StorageFaultTest, ATakeWithoutRoomIsRefusedBeforeAnyShot) {
  Conn c(daemon_->socket());
  const json info = c.ok("session.open", {{"subject", "emily"}});
  arm("full");
  const json e = c.err("capture.start", {{"expression", "smile"}});
  EXPECT_EQ(e["code"], -32006) << e.dump();
  EXPECT_EQ(e["data"].value("reason", ""), "disk_full") << e.dump();
  // The message names what the take needs and what is free (1 MiB).
  EXPECT_NE(e["message"].get<std::string>().find("bytes on "), std::string::npos) << e.dump();
  EXPECT_NE(e["message"].get<std::string>().find(", 1048576 free"), std::string::npos) << e.dump();
  disarm();
  const fs::path session = info["path"].get<std::string>();
  EXPECT_FALSE(fs::exists(session / "takes"));
  EXPECT_EQ(c.ok("rig.status")["state"], "idle");
  const json t = c.ok("capture.start", {{"expression", "smile"}});
  const json r = c.ok("capture.wait", {{"take_id", t["take_id"]}, {"timeout_s", 120}}, 130000);
  EXPECT_EQ(r["status"], "complete");
  c.ok("session.close");
}

}  // namespace
}  // namespace polarig::simtest
