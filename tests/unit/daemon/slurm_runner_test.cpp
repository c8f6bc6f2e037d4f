// The slurm runner's decisions against stand-in scheduler commands (sbatch,
// scontrol, sacct, scancel as shell scripts in reconstruction.slurm.bin_dir):
// what it asks when slurmctld has forgotten a job, the geometry job after
// the maps, a restart in the geometry phase, a deleted take. The real
// cluster is tests/slurm/slurm_runner_test.sh.
#include "slurm_runner.h"

#include <gtest/gtest.h>
#include <unistd.h>

#include <condition_variable>
#include <fstream>
#include <mutex>

namespace polarig::daemon {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using namespace std::chrono_literals;

// The stand-ins answer from files the test writes: scontrol.<job>, sacct.<job>.
// sbatch hands out 1001, 1002, ... and keeps each call's arguments.
const char* kSbatch = R"(#!/bin/sh
d=$(dirname "$0")
for a in "$@"; do [ "$a" = --wait ] && exit 0; done
n=$(cat "$d/next" 2>/dev/null || echo 1001)
echo $((n + 1)) >"$d/next.tmp" && mv "$d/next.tmp" "$d/next"
printf '%s\n' "$@" >"$d/args.tmp" && mv "$d/args.tmp" "$d/sbatch.$n.args"
echo "$n"
)";
const char* kScontrol = R"(#!/bin/sh
f="$(dirname "$0")/scontrol.$4"
[ -f "$f" ] && { cat "$f"; exit 0; }
echo "slurm_load_jobs error: Invalid job id specified" >&2
exit 1
)";
const char* kSacct = R"(#!/bin/sh
f="$(dirname "$0")/sacct.$5"
[ -f "$f" ] && { cat "$f"; exit 0; }
echo "sacct: error: Slurm accounting storage is disabled" >&2
exit 1
)";
const char* kScancel = R"(#!/bin/sh
echo "$@" >>"$(dirname "$0")/scancel.log"
)";

class SlurmRunnerFake : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/polarig-slurm-fake.XXXXXX";
    ASSERT_NE(::mkdtemp(tmpl), nullptr);
    root_ = tmpl;
    bin_ = root_ / ".bin";
    fs::create_directories(bin_);
    for (const auto& [name, text] : {std::pair{"sbatch", kSbatch}, {"scontrol", kScontrol}, {"sacct", kSacct},
                                     {"scancel", kScancel}}) {
      std::ofstream(bin_ / name) << text;
      fs::permissions(bin_ / name, fs::perms::owner_all);
    }
    take_ = root_ / "emily" / "20261217T120000Z-0001" / "takes" / "001-neutral";
    fs::create_directories(take_);
    options_.bin_dir = bin_.string();
    options_.poll_interval_s = 0.05;
    options_.max_retries = 2;
    options_.probe_timeout_s = 20;
  }
  void TearDown() override {
    if (runner_) runner_->stop();
    fs::remove_all(root_);
  }

  // take.json of two cameras; `calibrated`: with a calibration, so the
  // take has geometry to make.
  void writeTake(bool calibrated, const json& qc = json()) {
    constexpr double kCos = 0.984807753012, kSin = 0.173648177667;  // 10 degrees each side, as the sim rig
    json cams = json::array();
    for (const auto& [id, sign] : {std::pair{"cam0", 1.0}, {"cam1", -1.0}})
      cams.push_back({{"id", id}, {"width", 64}, {"height", 48},
                      {"intrinsics", {{"fx", 180.0}, {"fy", 180.0}, {"cx", 31.5}, {"cy", 23.5}}},
                      {"rotation", {kCos, 0.0, sign * kSin, 0.0, -1.0, 0.0, sign * kSin, 0.0, -kCos}},
                      {"translation", {0.0, 0.0, 1.0}}});
    json m = {{"take_id", "001-neutral"}, {"status", "complete"}, {"cameras", cams}};
    if (calibrated) m["calibration"] = {{"id", "fnv1a64:0000000000000001"}, {"file", "/nowhere/calibration.json"}};
    if (!qc.is_null()) m["qc"] = qc;
    atomicWrite(take_ / "take.json", m.dump());
  }
  void writeMaps() {
    for (const char* cam : {"cam0", "cam1"}) {
      fs::create_directories(take_ / "recon" / cam);
      atomicWrite(take_ / "recon" / cam / "recon.json",
                  json{{"metrics", {{"valid_fraction", 0.9}, {"retake_advised", false}}},
                       {"outputs", {{"normal_diffuse", "normal_diffuse.exr"}}}}
                      .dump());
    }
  }
  static void atomicWrite(const fs::path& p, const std::string& text) {
    std::ofstream(p.string() + ".tmp") << text;
    fs::rename(p.string() + ".tmp", p);
  }
  // What scontrol show job -o says of an array's tasks (or of a plain job: index -1).
  void scontrol(const std::string& job, const std::vector<std::pair<int, std::string>>& tasks) {
    std::string text;
    for (const auto& [i, state] : tasks) {
      text += "JobId=" + job + (i < 0 ? "" : " ArrayJobId=" + job + " ArrayTaskId=" + std::to_string(i)) +
              " JobState=" + state.substr(0, state.find(' ')) + " ExitCode=" +
              (state.find(' ') == std::string::npos ? "0" : state.substr(state.find(' ') + 1)) + ":0\n";
    }
    atomicWrite(bin_ / ("scontrol." + job), text);
  }

  void start() {
    makeRunner();
    runner_->start();
  }
  void makeRunner() {
    runner_ = std::make_unique<SlurmRunner>(
        options_, root_, std::vector<std::string>{}, 4,
        [this](const std::string& type, json fields) {
          std::lock_guard<std::mutex> g(mutex_);
          fields["type"] = type;
          events_.push_back(std::move(fields));
          cv_.notify_all();
        },
        [this](const std::string&, const fs::path&, const json& qc) {
          std::lock_guard<std::mutex> g(mutex_);
          qc_ = qc;
        });
  }
  json waitEvent() {
    std::unique_lock<std::mutex> lock(mutex_);
    if (!cv_.wait_for(lock, 30s, [&] { return !events_.empty(); })) return json();
    return events_.front();
  }
  bool waitFile(const fs::path& p) {
    for (int i = 0; i < 600; ++i) {
      if (fs::exists(p)) return true;
      std::this_thread::sleep_for(50ms);
    }
    return false;
  }
  std::string args(const std::string& job) {
    std::ifstream in(bin_ / ("sbatch." + job + ".args"));
    return {std::istreambuf_iterator<char>(in), {}};
  }

  fs::path root_, bin_, take_;
  config::SlurmOptions options_;
  std::unique_ptr<SlurmRunner> runner_;
  std::mutex mutex_;
  std::condition_variable cv_;
  std::vector<json> events_;
  json qc_;
};

TEST(SlurmParse, ScontrolAndSacctGiveEachTaskItsState) {
  auto sc = parseScontrolJobs(
      "JobId=7 ArrayJobId=5 ArrayTaskId=2 JobState=FAILED ExitCode=3:0\n"
      "JobId=5 ArrayJobId=5 ArrayTaskId=0-1,4 JobState=PENDING ExitCode=0:0\n");
  ASSERT_EQ(sc.size(), 4u);
  EXPECT_EQ(sc[2].state, "FAILED");
  EXPECT_EQ(sc[2].exit_code, 3);
  EXPECT_EQ(sc[4].state, "PENDING");
  EXPECT_FALSE(sc[4].terminal());
  auto plain = parseScontrolJobs("JobId=9 JobName=polarig-geometry JobState=COMPLETED ExitCode=0:0\n");
  ASSERT_EQ(plain.size(), 1u);
  EXPECT_TRUE(plain[0].succeeded());

  auto sa = parseSacctJobs("12_0|COMPLETED|0:0\n12_1|CANCELLED by 0|0:15\n12_1.batch|CANCELLED|0:15\n"
                           "12_[2-3%1]|PENDING|0:0\n");
  ASSERT_EQ(sa.size(), 4u);
  EXPECT_TRUE(sa[0].succeeded());
  EXPECT_EQ(sa[1].state, "CANCELLED");
  EXPECT_TRUE(sa[1].terminal());
  EXPECT_EQ(sa[3].state, "PENDING");
  auto job = parseSacctJobs("13|FAILED|2:0\n13.batch|FAILED|2:0\n");
  ASSERT_EQ(job.size(), 1u);
  EXPECT_EQ(job[0].exit_code, 2);
  EXPECT_TRUE(parseSacctJobs("").empty());
}

// slurmctld has forgotten the array (MinJobAge): sacct answers, and its
// answer decides, even where the take's files would say otherwise.
TEST_F(SlurmRunnerFake, AForgottenJobIsAskedOfSacct) {
  writeTake(false);
  scontrol("1001", {{0, "RUNNING"}, {1, "RUNNING"}});
  start();
  runner_->submit("001-neutral", take_);
  ASSERT_TRUE(waitFile(bin_ / "sbatch.1001.args"));
  EXPECT_NE(args("1001").find("--array=0,1\n"), std::string::npos) << args("1001");
  writeMaps();  // both cameras' files are there ...
  atomicWrite(bin_ / "sacct.1001", "1001_0|COMPLETED|0:0\n1001_1|FAILED|1:0\n");  // ... but cam1's task failed
  fs::remove(bin_ / "scontrol.1001");
  ASSERT_TRUE(waitFile(bin_ / "sbatch.1002.args"));
  EXPECT_NE(args("1002").find("--array=1\n"), std::string::npos) << args("1002");
  atomicWrite(bin_ / "sacct.1002", "1002_1|COMPLETED|0:0\n");
  const json e = waitEvent();
  ASSERT_EQ(e.value("type", ""), "reconstruction.completed") << e.dump();
  EXPECT_EQ(e["job_ids"], json({"1001", "1002"}));
  EXPECT_EQ(e["geometry"].value("skipped", ""), "take.json names no calibration (polarig calibrate, then the rig "
                                                "config's \"calibration\")");
  EXPECT_FALSE(e.contains("geometry_job_ids"));
  EXPECT_FALSE(fs::exists(bin_ / "sbatch.1003.args"));  // no geometry job
  EXPECT_EQ(runner_->counters()["slurm_retries"], 1);
}

// Every camera done: one geometry job; its first attempt is forgotten without
// a result (failed), the second writes one. The event carries what it wrote.
TEST_F(SlurmRunnerFake, TheGeometryJobRunsAfterTheMapsAndIsRetried) {
  writeTake(true);
  scontrol("1001", {{0, "RUNNING"}, {1, "RUNNING"}});
  scontrol("1003", {{-1, "RUNNING"}});
  start();
  runner_->submit("001-neutral", take_);
  ASSERT_TRUE(waitFile(bin_ / "sbatch.1001.args"));
  writeMaps();
  scontrol("1001", {{0, "COMPLETED"}, {1, "COMPLETED"}});
  ASSERT_TRUE(waitFile(bin_ / "sbatch.1002.args"));
  const std::string g = args("1002");
  EXPECT_EQ(g.find("--array"), std::string::npos) << g;
  EXPECT_NE(g.find(" --json reconstruct '" + take_.string() + "' --geometry-only --threads 2 >"), std::string::npos)
      << g;
  EXPECT_NE(g.find("--output=" + (take_ / "recon-jobs" / "%j_geometry.log").string()), std::string::npos) << g;
  ASSERT_TRUE(waitFile(bin_ / "sbatch.1003.args"));  // 1002: no state, no result: failed, retried
  const json geometry = {{"outputs", {{"cam0", {{"dir", "d"}, {"mesh", "d/mesh.ply"}}}}},
                         {"metrics", {{"cam0", {{"coverage", 0.5}}}}},
                         {"seconds", 1.25}};
  atomicWrite(take_ / "recon-jobs" / "1003_geometry.json", json{{"geometry", geometry}}.dump());
  scontrol("1003", {{-1, "COMPLETED"}});
  const json e = waitEvent();
  ASSERT_EQ(e.value("type", ""), "reconstruction.completed") << e.dump();
  EXPECT_EQ(e["geometry"], geometry);
  EXPECT_EQ(e["job_ids"], json({"1001"}));
  EXPECT_EQ(e["geometry_job_ids"], json({"1002", "1003"}));
  std::lock_guard<std::mutex> lock(mutex_);
  EXPECT_EQ(qc_.value("state", ""), "done") << qc_.dump();
  EXPECT_EQ(qc_["geometry_job_ids"], json({"1002", "1003"}));
  EXPECT_EQ(runner_->counters()["slurm_geometry_jobs"], 2);
}

// A geometry job that fails every time leaves the maps done, as the local
// runner does; the event says why in polarig's words, with the log's tail.
TEST_F(SlurmRunnerFake, AFailedGeometryJobLeavesTheMapsDone) {
  options_.max_retries = 0;
  writeTake(true);
  writeMaps();
  scontrol("1001", {{0, "COMPLETED"}, {1, "COMPLETED"}});
  scontrol("1002", {{-1, "FAILED 2"}});
  fs::create_directories(take_ / "recon-jobs");
  std::ofstream(take_ / "recon-jobs" / "1002_geometry.log")
      << "polarig: reconstruct: geometry: cameras cam0 and cam1 do not overlap on the subject (no pixel matched)\n";
  start();
  runner_->submit("001-neutral", take_);
  const json e = waitEvent();
  ASSERT_EQ(e.value("type", ""), "reconstruction.completed") << e.dump();
  EXPECT_EQ(e["geometry"].value("error", ""),
            "cameras cam0 and cam1 do not overlap on the subject (no pixel matched) (geometry job 1002 FAILED, exit 2)");
  EXPECT_EQ(e["geometry"].value("reason", ""), "job_failed");
  EXPECT_NE(e["geometry"].value("log", "").find("do not overlap"), std::string::npos);
  EXPECT_EQ(e["outputs"]["cam1"].value("dir", ""), (take_ / "recon" / "cam1").string());
  EXPECT_EQ(runner_->counters()["slurm_geometry_failed"], 1);
  std::lock_guard<std::mutex> lock(mutex_);
  EXPECT_EQ(qc_.value("state", ""), "done");
}

// A polarigd restarted while the geometry job ran follows that job (from
// take.json's qc); the same take handed in again is not submitted twice.
TEST_F(SlurmRunnerFake, ARestartFollowsTheGeometryJobAgain) {
  writeTake(true, {{"state", "pending"}, {"runner", "slurm"}, {"cameras", {"cam0", "cam1"}},
                   {"job_ids", {"900"}}, {"job_id", "900"}, {"indices", {0, 1}}, {"done", {"cam0", "cam1"}},
                   {"attempts", {{"cam0", 1}, {"cam1", 1}}}, {"submitted_unix", 1.0}, {"phase", "geometry"},
                   {"maps_seconds", 4.5}, {"geometry_job_id", "901"}, {"geometry_job_ids", {"901"}},
                   {"geometry_attempts", 1}, {"geometry_submitted_unix", 5.0}});
  writeMaps();
  fs::create_directories(take_ / "recon-jobs");
  atomicWrite(take_ / "recon-jobs" / "901_geometry.json",
              json{{"geometry", {{"outputs", json::object()}, {"metrics", json::object()}, {"seconds", 2.0}}}}.dump());
  // 901 is forgotten by slurmctld and sacct: its result file decides.
  // Handed in as polarigd does with a take whose qc is pending (before the
  // runner has resumed it, as there, where the probe job comes first).
  makeRunner();
  runner_->submit("001-neutral", take_);
  runner_->start();
  const json e = waitEvent();
  ASSERT_EQ(e.value("type", ""), "reconstruction.completed") << e.dump();
  EXPECT_EQ(e["geometry"].value("seconds", 0.0), 2.0);
  EXPECT_EQ(e.value("seconds", 0.0), 4.5);
  EXPECT_EQ(e["job_ids"], json({"900"}));
  EXPECT_EQ(e["geometry_job_ids"], json({"901"}));
  std::this_thread::sleep_for(300ms);  // a few polls more: nothing else happens
  EXPECT_FALSE(fs::exists(bin_ / "sbatch.1001.args"));
  const json c = runner_->counters();
  EXPECT_EQ(c["slurm_takes_resumed"], 1);
  EXPECT_EQ(c["slurm_takes_already_followed"], 1);
  std::lock_guard<std::mutex> lock(mutex_);
  EXPECT_EQ(events_.size(), 1u);
}

// A take deleted while its jobs run: they are cancelled.
TEST_F(SlurmRunnerFake, ADeletedTakesJobsAreCancelled) {
  writeTake(false);
  scontrol("1001", {{0, "RUNNING"}, {1, "PENDING"}});
  start();
  runner_->submit("001-neutral", take_);
  ASSERT_TRUE(waitFile(bin_ / "sbatch.1001.args"));
  fs::remove_all(take_);
  const json e = waitEvent();
  ASSERT_EQ(e.value("type", ""), "reconstruction.failed") << e.dump();
  EXPECT_EQ(e.value("reason", ""), "take_deleted");
  std::ifstream in(bin_ / "scancel.log");
  std::string line;
  std::getline(in, line);
  EXPECT_EQ(line, "1001");
}

}  // namespace
}  // namespace polarig::daemon
