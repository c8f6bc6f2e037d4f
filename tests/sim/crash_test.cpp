// polarigd killed with SIGKILL at a few hundred points (start-up, take start,
// shots, frame writes and manifest rewrites, the final manifest,
// reconstruction), restarted after each. After every restart: no temporary
// file, space reserve or reconstruction staging directory of an earlier run
// is left, no take is "capturing", and every shot a shot.completed event
// acknowledged is in its take.json with its frames on disk at their recorded
// size. At the end no qc is "pending". Label "crash". Bounded in time: it
// stops at POLARIG_CRASH_POINTS kills (default 200) or after
// POLARIG_CRASH_SECONDS (default 75) of killing, whichever comes first, and
// prints how many points it reached.
#include <sys/stat.h>

#include <cstdlib>
#include <map>
#include <random>
#include <set>

#include "daemon_fixture.h"

namespace polarig::simtest {
namespace {

// The embedded rig with 256 x 192 cameras (a quarter of its resolution), so
// a cycle is short and a few hundred takes fit on any disk.
json smallRig() {
  json rig = readJson(fs::path(POLARIG_SOURCE_DIR) / "config/rig.sim.json");
  for (auto& d : rig["devices"]) {
    if (d["kind"] != "camera") continue;
    auto& k = d["calibration"];
    k["width"] = 256;
    k["height"] = 192;
    for (const char* f : {"fx", "fy"}) k[f] = k[f].get<double>() / 4;
    k["cx"] = 127.5;
    k["cy"] = 95.5;
  }
  return rig;
}

struct Acked {
  int index = 0;
  std::set<std::string> files;  // absolute
};

bool isLeftover(const std::string& name) {
  return name.find(".tmp.") != std::string::npos || name.find(".tmp-") != std::string::npos ||
         name == ".manifest-reserve";
}

// Modification time in ns (CLOCK_REALTIME).
std::int64_t mtimeNs(const fs::path& p) {
  struct stat st {};
  if (::lstat(p.c_str(), &st) != 0) return 0;
  return static_cast<std::int64_t>(st.st_mtim.tv_sec) * 1'000'000'000 + st.st_mtim.tv_nsec;
}

std::int64_t realtimeNs() {
  timespec ts{};
  ::clock_gettime(CLOCK_REALTIME, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

std::vector<fs::path> takeDirs(const fs::path& storage) {
  std::vector<fs::path> out;
  if (!fs::exists(storage)) return out;
  for (const auto& e : fs::recursive_directory_iterator(storage))
    if (e.path().filename() == "take.json") out.push_back(e.path().parent_path());
  return out;
}

class CrashCheck {
 public:
  explicit CrashCheck(fs::path storage) : storage_(std::move(storage)) {}

  void acknowledge(const json& e) {
    Acked a;
    a.index = e.value("shot", -1);
    for (const auto& f : e.value("frames", json::array())) a.files.insert(f.value("file", ""));
    acked_[e.value("take_id", "")].push_back(std::move(a));
    ++acked_shots_;
  }

  // What a restarted daemon must have left: called once its socket answers
  // (recovery is done before that). Temporaries newer than `started_ns` are
  // the new daemon's own (a reconstruction queued again).
  void afterRestart(std::int64_t started_ns, int point) {
    for (const auto& e : fs::recursive_directory_iterator(storage_)) {
      const std::string name = e.path().filename().string();
      if (isLeftover(name) && mtimeNs(e.path()) < started_ns)
        ADD_FAILURE() << "point " << point << ": left over after the restart: " << e.path();
    }
    std::map<std::string, json> manifests;
    for (const auto& take : takeDirs(storage_)) {
      const json m = readJson(take / "take.json");
      EXPECT_NE(m.value("status", ""), "capturing") << "point " << point << ": " << take;
      manifests[take.filename().string()] = m;
      paths_[take.filename().string()] = take;
    }
    for (const auto& [take_id, shots] : acked_) {
      auto it = manifests.find(take_id);
      if (it == manifests.end()) {
        ADD_FAILURE() << "point " << point << ": take " << take_id << " with acknowledged shots is gone";
        continue;
      }
      for (const Acked& a : shots) {
        bool found = false;
        for (const auto& s : it->second.value("shots", json::array())) {
          if (s.value("index", -2) != a.index) continue;
          std::set<std::string> files;
          for (const auto& f : s["frames"]) {
            const fs::path p = paths_[take_id] / f.value("file", "");
            files.insert(p.string());
            std::error_code ec;
            if (fs::file_size(p, ec) != f.value("bytes", std::uint64_t{0}) || ec)
              ADD_FAILURE() << "point " << point << ": frame " << p << " is not its recorded size";
          }
          if (files == a.files) found = true;
        }
        if (!found) {
          ++lost_;
          ADD_FAILURE() << "point " << point << ": acknowledged shot " << a.index << " of " << take_id
                        << " is not in take.json";
        }
      }
    }
  }

  // Takes whose qc is still pending, on disk.
  int pendingQc() const {
    int n = 0;
    for (const auto& take : takeDirs(storage_)) {
      const json m = readJson(take / "take.json");
      if (m.contains("qc") && m["qc"].is_object() && m["qc"].value("state", "") == "pending") ++n;
    }
    return n;
  }

  int ackedShots() const { return acked_shots_; }
  int lost() const { return lost_; }

 private:
  fs::path storage_;
  std::map<std::string, std::vector<Acked>> acked_;
  std::map<std::string, fs::path> paths_;
  int acked_shots_ = 0;
  int lost_ = 0;
};

TEST(Crash, KilledAtHundredsOfPointsLosesNoAcknowledgedFrame) {
  const int points = std::getenv("POLARIG_CRASH_POINTS") ? std::atoi(std::getenv("POLARIG_CRASH_POINTS")) : 200;
  const int seconds = std::getenv("POLARIG_CRASH_SECONDS") ? std::atoi(std::getenv("POLARIG_CRASH_SECONDS")) : 75;
  const auto budget_end = std::chrono::steady_clock::now() + std::chrono::seconds(seconds);
  const fs::path dir = makeTempDir();
  const fs::path config = dir / "rig.json";
  std::ofstream(config) << smallRig().dump(2);
  Daemon daemon(dir);
  CrashCheck check(daemon.storage());
  std::mt19937 rng(20261217);
  std::map<std::string, int> phases;  // where each kill landed, from the events seen before it
  const std::vector<std::string> args = {"--config", config.string()};

  int point = 0;
  for (; point < points && std::chrono::steady_clock::now() < budget_end; ++point) {
    if (point % 8 == 7) {
      // Killed during start-up: while recovering, opening devices, or just
      // after the socket appeared.
      const pid_t pid = Daemon::spawn({POLARIGD_BINARY, "--config", config.string(), "--socket",
                                       daemon.socket().string(), "--storage", daemon.storage().string()},
                                      daemon.log());
      std::this_thread::sleep_for(std::chrono::microseconds(std::uniform_int_distribution<int>(0, 150000)(rng)));
      ::kill(pid, SIGKILL);
      ::waitpid(pid, nullptr, 0);
      ++phases["start-up"];
      continue;
    }
    const std::int64_t started = realtimeNs();
    daemon.start(args);
    if (::testing::Test::HasFatalFailure()) break;
    check.afterRestart(started, point);
    Conn c(daemon.socket());
    c.ok("events.subscribe", {{"topics", {"shot.", "take.", "reconstruction."}}});
    c.ok("session.open", {{"subject", "crash"}});
    const json t = c.ok("capture.start", {{"expression", "e" + std::to_string(point)}});
    // Uniform over the take (about 0.3 s here) and its reconstruction. Every
    // third point waits for the take's end first, then kills within 100 ms:
    // on a loaded machine the take alone outlasts the uniform window, and
    // the reconstruction would never be hit.
    const bool after_take = point % 3 == 2;
    auto kill_at = std::chrono::steady_clock::now() +
                   (after_take ? std::chrono::microseconds(30'000'000)
                               : std::chrono::microseconds(std::uniform_int_distribution<int>(0, 600000)(rng)));
    std::string phase = "take start";
    while (std::chrono::steady_clock::now() < kill_at) {
      const auto left = std::chrono::duration_cast<milliseconds>(kill_at - std::chrono::steady_clock::now());
      auto e = c.client().nextEvent(std::max(left, milliseconds(1)));
      if (!e.ok()) continue;
      const std::string type = e.params.value("type", "");
      if (type == "shot.completed") {
        check.acknowledge(e.params);
        phase = "shots";
      } else if (type.rfind("take.", 0) == 0 && type != "take.started") {
        phase = "reconstruction";
        if (after_take)
          kill_at = std::chrono::steady_clock::now() +
                    std::chrono::microseconds(std::uniform_int_distribution<int>(0, 100000)(rng));
      } else if (type.rfind("reconstruction.", 0) == 0) {
        phase = "idle";
      }
    }
    daemon.stop(SIGKILL);
    ++phases[phase];
  }

  const std::int64_t started = realtimeNs();
  daemon.start(args);
  check.afterRestart(started, point);
  // Pending reconstructions were queued again (or skipped): they end.
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
  while (check.pendingQc() > 0 && std::chrono::steady_clock::now() < deadline)
    std::this_thread::sleep_for(milliseconds(100));
  EXPECT_EQ(check.pendingQc(), 0);
  EXPECT_EQ(daemon.stop(), 0);
  EXPECT_EQ(check.lost(), 0);
  EXPECT_GE(point, 30) << "too few kill points in " << seconds << " s";
  EXPECT_GT(check.ackedShots(), point);  // the kills did land among shots
  std::string where;
  for (const auto& [p, n] : phases) where += " " + p + "=" + std::to_string(n);
  std::printf("%d kill points:%s; %d acknowledged shots checked, %d lost\n", point, where.c_str(),
              check.ackedShots(), check.lost());
  for (const char* p : {"start-up", "shots", "reconstruction"}) EXPECT_GT(phases[p], 0) << p;
  if (!::testing::Test::HasFailure()) fs::remove_all(dir);
}

}  // namespace
}  // namespace polarig::simtest
