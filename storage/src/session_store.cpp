#include "polarig/storage/session_store.h"

#include <fcntl.h>
#include <signal.h>
#include <sys/statvfs.h>
#include <sys/types.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <chrono>
#include <cstdio>
#include <ctime>
#include <map>
#include <random>
#include <set>
#include <thread>

#include <spdlog/spdlog.h>

#include "polarig/common/files.h"
#include "polarig/common/pi_mutex.h"

namespace polarig::storage {

namespace fs = std::filesystem;
using nlohmann::json;

namespace {

constexpr const char* kSessionFormat = "polarig.session/1";
constexpr const char* kTakeFormat = "polarig.take/1";
constexpr const char* kSessionFile = "session.json";
constexpr const char* kTakeFile = "take.json";
// Space set aside at take start for the final take.json and session.json, so
// a take that fills the disk still ends in the state capture.wait reports.
constexpr const char* kReserveFile = ".manifest-reserve";
constexpr const char* kLockFile = "polarigd.lock";

// Fields of take.json that annotate()/finish()/TakeHeader::extra may not
// replace: they are what readers rely on and what this module keeps true.
const std::set<std::string> kReservedTakeKeys = {
    "format", "take_id", "expression", "session_id", "subject", "status",
    "started_at", "ended_at", "shots", "failed_shots", "attachments"};
const std::set<std::string> kReservedShotKeys = {"index", "pattern", "polarization",
                                                 "trigger_time_ns", "frames", "superseded"};
const std::set<std::string> kReservedSessionKeys = {"format",    "session_id", "subject",
                                                    "opened_at", "closed_at",  "closed",
                                                    "takes"};

// One path component that cannot leave its parent directory. Names are
// validated by callers (isValidName); this is the second line of defence.
bool safeComponent(std::string_view s) {
  return !s.empty() && s.size() <= 255 && s != "." && s != ".." &&
         s.find('/') == std::string_view::npos && s.find('\0') == std::string_view::npos;
}

bool validName(std::string_view s) { return isValidName(s) && safeComponent(s); }


std::string utcNow() { return isoUtc(std::chrono::system_clock::now()); }

std::string compactUtc(std::chrono::system_clock::time_point t) {
  const std::time_t secs = std::chrono::system_clock::to_time_t(t);
  std::tm tm{};
  gmtime_r(&secs, &tm);
  char buf[64];
  std::snprintf(buf, sizeof buf, "%04d%02d%02dT%02d%02d%02dZ", tm.tm_year + 1900, tm.tm_mon + 1,
                tm.tm_mday, tm.tm_hour, tm.tm_min, tm.tm_sec);
  return buf;
}

Status writeJson(const fs::path& path, const json& j) {
  return writeFileAtomic(path, j.dump(2) + "\n", true);
}

Result<json> readJson(const fs::path& path) {
  auto text = readFile(path);
  if (!text) return std::move(text).error();
  json j = json::parse(*text, nullptr, false);
  if (j.is_discarded() || !j.is_object()) {
    return makeError(ErrorCode::Storage, "io_error", path.string() + " is not a JSON object");
  }
  return j;
}

std::string str(const json& j, const char* key) {
  auto it = j.find(key);
  return it != j.end() && it->is_string() ? it->get<std::string>() : std::string();
}

// True only for a boolean true: a hand-edited manifest ("closed": "yes") must
// not make json::value() throw, least of all in start-up recovery.
bool flag(const json& j, const char* key) {
  auto it = j.find(key);
  return it != j.end() && it->is_boolean() && it->get<bool>();
}

Error storageContext(Error e, const std::string& what) {
  // Keep the reason (disk_full vs io_error) and the path the inner error names.
  e.message = what + ": " + e.message;
  return e;
}

json errorJson(const Error& e) { return json{{"reason", e.reason}, {"message", e.message}}; }

bool isDir(const fs::path& p) {
  std::error_code ec;
  return fs::is_directory(p, ec);
}

std::vector<fs::path> subdirs(const fs::path& dir) {
  std::vector<fs::path> out;
  std::error_code ec;
  for (fs::directory_iterator it(dir, ec), end; !ec && it != end; it.increment(ec)) {
    const std::string name = it->path().filename().string();
    if (name.empty() || name[0] == '.') continue;
    std::error_code ec2;
    if (it->is_directory(ec2)) out.push_back(it->path());
  }
  std::sort(out.begin(), out.end());
  return out;
}

// files.cpp names temporaries ".<name>.tmp.<pid>.<n>". Those of a process
// that no longer runs were left by a crash and will never be renamed.
void removeDeadTemporaries(const fs::path& dir) {
  std::error_code ec;
  for (fs::recursive_directory_iterator it(dir, ec), end; !ec && it != end; it.increment(ec)) {
    const std::string name = it->path().filename().string();
    const auto pos = name.rfind(".tmp.");
    if (name.empty() || name[0] != '.' || pos == std::string::npos) continue;
    const std::string rest = name.substr(pos + 5);
    const auto dot = rest.find('.');
    const long pid = std::strtol(rest.substr(0, dot).c_str(), nullptr, 10);
    if (pid <= 0) continue;
    if (::kill(static_cast<pid_t>(pid), 0) == 0 || errno != ESRCH) continue;
    std::error_code ec2;
    if (fs::remove(it->path(), ec2)) spdlog::info("storage: removed stale {}", it->path().string());
  }
}

// What the final rewrite of take.json and session.json may need: a generous
// bound on a manifest entry per shot and camera (frames, timing, frame_times),
// the take's fixed part and the session manifest as it is now.
std::uint64_t manifestReserveBytes(std::size_t shots, std::size_t cameras, std::size_t fixed_bytes) {
  return (64u << 10) + 2 * fixed_bytes + 4096u * (shots + 4) * std::max<std::size_t>(1, cameras);
}

// Sets `bytes` aside in `file` (posix_fallocate: real blocks, not a sparse
// hole). Best effort: a take whose reserve failed still runs; its final
// rewrite just has no room held for it.
void makeReserve(const fs::path& file, std::uint64_t bytes) {
  const FileModes modes = fileModes();
  const int fd = ::open(file.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, modes.file);
  if (fd < 0) {
    spdlog::warn("storage: no manifest reserve at {}: {}", file.string(), std::strerror(errno));
    return;
  }
  const int rc = ::posix_fallocate(fd, 0, static_cast<off_t>(bytes));
  ::close(fd);
  if (rc != 0) {
    spdlog::warn("storage: no manifest reserve at {}: {}", file.string(), std::strerror(rc));
    std::error_code ec;
    fs::remove(file, ec);
  }
}

void releaseReserve(const fs::path& take_dir) {
  std::error_code ec;
  fs::remove(take_dir / kReserveFile, ec);
}

// Reconstruction's staging directories (recon/.<camera>.tmp-XXXXXX, and
// ".old" beside them while outputs are swapped): a daemon killed while
// reconstructing leaves them; they are never renamed into place.
void removeReconTemporaries(const fs::path& take_dir) {
  std::error_code ec;
  const fs::path recon = take_dir / "recon";
  if (!fs::is_directory(recon, ec)) return;
  std::vector<fs::path> stale;
  for (fs::directory_iterator it(recon, ec), end; !ec && it != end; it.increment(ec)) {
    const std::string name = it->path().filename().string();
    if (name.size() > 1 && name[0] == '.' && name.find(".tmp-") != std::string::npos) stale.push_back(it->path());
  }
  for (const auto& p : stale) {
    std::error_code ec2;
    if (fs::remove_all(p, ec2) != static_cast<std::uintmax_t>(-1) && !ec2)
      spdlog::info("storage: removed stale reconstruction temporary {}", p.string());
  }
}

// Frame files under frames/ that `take` does not name anywhere (shots,
// failed_shots, unlisted_frames): renamed into place by a writer thread of a
// daemon killed before the manifest naming them was rewritten. Complete
// (renamed only after the write, and synced first when storage.sync), but no
// shot.completed ever acknowledged them.
json unlistedFrames(const fs::path& take_dir, const json& take) {
  std::set<std::string> named;
  for (const char* list : {"shots", "failed_shots", "unlisted_frames"}) {
    auto it = take.find(list);
    if (it == take.end() || !it->is_array()) continue;
    for (const auto& e : *it) {
      if (!e.is_object()) continue;
      if (e.contains("file") && e["file"].is_string()) named.insert(e["file"].get<std::string>());
      auto fr = e.find("frames");
      if (fr == e.end() || !fr->is_array()) continue;
      for (const auto& f : *fr)
        if (f.is_object() && f.contains("file") && f["file"].is_string()) named.insert(f["file"].get<std::string>());
    }
  }
  json out = json::array();
  std::error_code ec;
  for (const auto& cam : subdirs(take_dir / "frames")) {
    std::vector<fs::path> files;
    for (fs::directory_iterator it(cam, ec), end; !ec && it != end; it.increment(ec)) {
      const std::string name = it->path().filename().string();
      std::error_code ec2;
      if (name.empty() || name[0] == '.' || !it->is_regular_file(ec2)) continue;
      files.push_back(it->path());
    }
    std::sort(files.begin(), files.end());
    for (const auto& f : files) {
      const std::string rel = f.lexically_relative(take_dir).generic_string();
      if (named.count(rel)) continue;
      std::error_code ec2;
      const auto bytes = fs::file_size(f, ec2);
      out.push_back({{"camera", cam.filename().string()}, {"file", rel}, {"bytes", ec2 ? 0 : bytes}});
    }
  }
  return out;
}

SessionInfo infoFrom(const json& manifest, const fs::path& dir) {
  SessionInfo info;
  info.session_id = str(manifest, "session_id");
  if (info.session_id.empty()) info.session_id = dir.filename().string();
  info.subject = str(manifest, "subject");
  info.path = dir;
  auto takes = manifest.find("takes");
  info.takes = takes != manifest.end() && takes->is_array() ? static_cast<int>(takes->size()) : 0;
  info.closed = flag(manifest, "closed");
  return info;
}

bool validStatus(const std::string& s) {
  return s == "complete" || s == "failed" || s == "aborted" || s == "interrupted";
}

// A relative path under the take directory that cannot escape it.
Result<fs::path> attachmentPath(const fs::path& take_dir, const std::string& rel) {
  const auto bad = [&](const std::string& why) {
    return paramError("relative_path", "invalid_path",
                      "attachment path \"" + rel + "\" " + why + " (take " + take_dir.string() + ")");
  };
  if (rel.empty()) return bad("is empty");
  const fs::path p(rel);
  if (p.is_absolute() || rel.front() == '/') return bad("is absolute");
  std::vector<std::string> parts;
  for (const auto& c : p) {
    const std::string s = c.string();
    if (s.empty() || s == ".") continue;
    if (!safeComponent(s)) return bad("leaves the take directory");
    parts.push_back(s);
  }
  if (parts.empty()) return bad("names no file");
  if (parts.size() == 1 && parts[0] == kTakeFile) return bad("would replace the take manifest");
  if (parts[0] == "frames") return bad("would write among the frames");
  fs::path out = take_dir;
  for (const auto& s : parts) out /= s;
  return out;
}

}  // namespace

// ---------------------------------------------------------------------------

struct SessionStore::Impl {
  explicit Impl(fs::path r) : root(std::move(r)), rng(std::random_device{}()) {}

  struct Open {
    SessionInfo info;
    json manifest;
    int recording = 0;  // recorders of this session not yet finished
  };

  fs::path root;
  mutable std::mutex mutex;
  std::optional<Open> open;
  std::mt19937 rng;

  Status writeOpenLocked() { return writeJson(open->info.path / kSessionFile, open->manifest); }

  // Sets a take's status in its session's manifest: in memory if the session
  // is open, else on disk (a take may end after its session was closed by a
  // recovery, or in a test).
  // `error` ({reason, message, device}, or null; nullopt: left as it is) is
  // kept with the status, so that recovery can finish a take.json whose
  // final rewrite failed.
  Status setTakeStatus(const std::string& session_id, const fs::path& session_dir,
                       const std::string& take_id, const std::string& status, bool release,
                       const std::optional<json>& error = std::nullopt) {
    std::lock_guard<std::mutex> g(mutex);
    const auto update = [&](json& t) {
      t["status"] = status;
      if (!error) return;
      if (error->is_object())
        t["error"] = *error;
      else
        t.erase("error");
    };
    if (open && open->info.session_id == session_id) {
      if (release && open->recording > 0) --open->recording;
      for (auto& t : open->manifest["takes"]) {
        if (str(t, "take_id") == take_id) {
          update(t);
          return writeOpenLocked();
        }
      }
      return makeError(ErrorCode::NotFound, "no_such_take",
                       "take " + take_id + " is not in session " + session_id);
    }
    auto m = readJson(session_dir / kSessionFile);
    if (!m) return std::move(m).error();
    for (auto& t : (*m)["takes"]) {
      if (str(t, "take_id") == take_id) {
        update(t);
        return writeJson(session_dir / kSessionFile, *m);
      }
    }
    return makeError(ErrorCode::NotFound, "no_such_take",
                     "take " + take_id + " is not in session " + session_id);
  }

  // Every session directory on disk, as (manifest, dir).
  std::vector<std::pair<json, fs::path>> scanSessions(const std::optional<std::string>& subject) const {
    std::vector<std::pair<json, fs::path>> out;
    std::vector<fs::path> subjects;
    if (subject) {
      if (!validName(*subject)) return out;
      subjects.push_back(root / *subject);
    } else {
      subjects = subdirs(root);
    }
    for (const auto& s : subjects) {
      for (const auto& d : subdirs(s)) {
        if (open && open->info.path == d) {
          out.emplace_back(open->manifest, d);
          continue;
        }
        const fs::path file = d / kSessionFile;
        std::error_code ec;
        if (!fs::exists(file, ec)) continue;
        auto m = readJson(file);
        if (!m) {
          spdlog::warn("storage: skipping session {}: {}", d.string(), m.error().message);
          continue;
        }
        out.emplace_back(std::move(*m), d);
      }
    }
    std::sort(out.begin(), out.end(), [](const auto& a, const auto& b) {
      const auto ka = std::make_pair(str(a.first, "opened_at"), a.second.filename().string());
      const auto kb = std::make_pair(str(b.first, "opened_at"), b.second.filename().string());
      return ka < kb;
    });
    return out;
  }

  std::string newSessionId() {
    const auto now = std::chrono::system_clock::now();
    const std::string stamp = compactUtc(now);
    std::uniform_int_distribution<unsigned> dist(0, 0xffff);
    for (int attempt = 0;; ++attempt) {
      char suffix[8];
      std::snprintf(suffix, sizeof suffix, "%04x", dist(rng));
      std::string id = stamp + "-" + suffix;
      // Ids are looked up without a subject, so they must be unique across all.
      bool taken = false;
      for (const auto& s : subdirs(root)) {
        std::error_code ec;
        if (fs::exists(s / id, ec)) taken = true;
      }
      if (!taken || attempt > 1000) return id;
    }
  }

  void recoverSession(const fs::path& dir, int& takes_recovered, std::vector<SessionStore::TakeRef>& awaiting_qc) {
    const fs::path file = dir / kSessionFile;
    auto m = readJson(file);
    // An unreadable session.json is left as it is, but its takes are still
    // recovered: none may stay "capturing" because of it.
    const bool session_readable = m.ok();
    if (!session_readable)
      spdlog::warn("storage: cannot recover session {} (its takes are recovered, session.json is left "
                   "as it is): {}", dir.string(), m.error().message);
    json session = session_readable ? std::move(m).value() : json::object();
    bool changed = false;
    if (!session["takes"].is_array()) session["takes"] = json::array();
    for (const auto& take_dir : subdirs(dir / "takes")) {
      // Room held for a final rewrite that never came: freed first, so the
      // rewrite below has it.
      releaseReserve(take_dir);
      removeReconTemporaries(take_dir);
      const fs::path take_file = take_dir / kTakeFile;
      std::error_code ec;
      if (!fs::exists(take_file, ec)) continue;
      auto t = readJson(take_file);
      if (!t) {
        spdlog::warn("storage: cannot recover take {}: {}", take_dir.string(), t.error().message);
        continue;
      }
      json& take = *t;
      const std::string take_id = take_dir.filename().string();
      if (str(take, "status") == "capturing") {
        // The frames it names are complete (a manifest never names anything
        // else), so the take stays readable. If the take ended but its final
        // take.json could not be written (disk full), session.json has the
        // status and error it ended with; otherwise it was killed mid-take.
        std::string final_status = "interrupted";
        json final_error = nullptr;
        for (const auto& e : session["takes"]) {
          if (str(e, "take_id") != take_id) continue;
          if (validStatus(str(e, "status"))) final_status = str(e, "status");
          if (e.contains("error") && e["error"].is_object()) final_error = e["error"];
        }
        take["status"] = final_status;
        if (final_error.is_object()) take["error"] = final_error;
        if (take.value("ended_at", json()).is_null()) take["ended_at"] = utcNow();
        take["recovered_at"] = utcNow();
        json unlisted = unlistedFrames(take_dir, take);
        if (!unlisted.empty()) {
          json& list = take["unlisted_frames"];
          if (!list.is_array()) list = json::array();
          for (auto& f : unlisted) list.push_back(std::move(f));
          spdlog::warn("storage: take {}: {} frame file(s) on disk that no stored shot names; listed in "
                       "unlisted_frames",
                       take_dir.string(), unlisted.size());
        }
        if (Status st = writeJson(take_file, take); !st) {
          spdlog::error("storage: cannot mark {} {}: {}", take_dir.string(), final_status, st.error().message);
          continue;
        }
        ++takes_recovered;
        spdlog::warn("storage: take {} was left capturing; marked {}{}", take_dir.string(), final_status,
                     final_error.is_object() ? " (" + str(final_error, "reason") + ")" : std::string());
      }
      if (str(take, "status") == "complete" && take.contains("qc") && take["qc"].is_object() &&
          str(take["qc"], "state") == "pending")
        awaiting_qc.push_back({take_id, take_dir});
      const std::string status = str(take, "status");
      bool found = false;
      for (auto& e : session["takes"]) {
        if (str(e, "take_id") != take_id) continue;
        found = true;
        if (str(e, "status") != status) {
          e["status"] = status;
          changed = true;
        }
      }
      if (!found) {
        // Killed between writing take.json and session.json.
        session["takes"].push_back({{"take_id", take_id},
                                    {"expression", str(take, "expression")},
                                    {"status", status},
                                    {"path", "takes/" + take_id}});
        changed = true;
      }
    }
    if (!flag(session, "closed")) {
      // No session is open after a restart; say so rather than list it as open.
      session["closed"] = true;
      session["closed_at"] = utcNow();
      session["closed_by"] = "recovery";
      changed = true;
    }
    if (changed && session_readable) {
      std::sort(session["takes"].begin(), session["takes"].end(),
                [](const json& a, const json& b) { return str(a, "take_id") < str(b, "take_id"); });
      if (Status st = writeJson(file, session); !st) {
        spdlog::error("storage: cannot update {}: {}", file.string(), st.error().message);
      }
    }
  }
};

// ---------------------------------------------------------------------------

namespace {

// Shared by the recorder and the FrameWriter completions, which may outlive
// a call into the recorder.
class RecorderState : public std::enable_shared_from_this<RecorderState> {
 public:
  RecorderState(FrameWriter& writer, std::shared_ptr<SessionStore::Impl> store, std::string take_id,
                std::string session_id, fs::path dir, fs::path session_dir, json manifest,
                const std::vector<std::string>& cameras)
      : writer_(writer),
        store_(std::move(store)),
        take_id_(std::move(take_id)),
        session_id_(std::move(session_id)),
        dir_(std::move(dir)),
        session_dir_(std::move(session_dir)),
        ext_(extension(writer_.options().format)),
        manifest_(std::move(manifest)),
        camera_dirs_(cameras.begin(), cameras.end()) {}

  const std::string& takeId() const { return take_id_; }
  const fs::path& dir() const { return dir_; }

  void addShot(TakeRecorder::ShotIn&& shot, TakeRecorder::ShotStored on_stored);
  Status addAttachment(const std::string& rel, const std::string& bytes);
  void annotate(const json& fields);
  Status finish(const std::string& status, const json& fields);
  json manifest() const {
    std::lock_guard<PiMutex> g(mutex_);
    return manifest_;
  }
  bool finished() const {
    std::lock_guard<PiMutex> g(mutex_);
    return finished_;
  }

 private:
  struct Pending {
    json entry;                // without "frames"
    std::vector<json> frames;  // one per frame, "bytes" filled when written
    std::vector<bool> written;
    int remaining = 0;
    std::optional<Error> error;
    TakeRecorder::ShotStored on_stored;
  };
  struct Delivery {
    json entry;
    std::optional<Error> error;
    TakeRecorder::ShotStored on_stored;
  };

  void frameDone(std::uint64_t seq, std::size_t slot, WrittenFrame w);
  void collectReadyLocked();
  void deliverLocked(std::unique_lock<PiMutex>& lk);
  void mergeLocked(const json& fields, const char* what);

  FrameWriter& writer_;
  std::shared_ptr<SessionStore::Impl> store_;
  const std::string take_id_, session_id_;
  const fs::path dir_, session_dir_;
  const std::string ext_;

  mutable PiMutex mutex_;  // the take thread adds shots under it (SCHED_FIFO)
  std::condition_variable_any cv_;
  json manifest_;
  std::uint64_t next_seq_ = 0;
  std::map<std::uint64_t, Pending> pending_;  // by capture order
  std::deque<Delivery> deliveries_;
  bool dirty_ = false;        // manifest_ changed since take.json was written
  bool delivering_ = false;   // a thread is writing take.json / calling back
  std::thread::id deliverer_;  // that thread, so finish() from a callback fails instead of hanging
  bool finishing_ = false;
  bool finished_ = false;
  std::map<int, int> occurrences_;  // protocol index -> times added
  std::set<std::string> used_files_;
  std::set<std::string> camera_dirs_;  // frames/<camera>/ made by beginTake or addShot
  std::optional<Error> first_error_;
};

void RecorderState::addShot(TakeRecorder::ShotIn&& shot, TakeRecorder::ShotStored on_stored) {
  std::unique_lock<PiMutex> lk(mutex_);
  if (finishing_) {
    lk.unlock();
    Error e = makeError(ErrorCode::NotAllowed, "take_finished",
                        "take " + take_id_ + " has finished; shot " + std::to_string(shot.index) +
                            " was not stored");
    spdlog::error("storage: {}", e.message);
    if (on_stored) on_stored(json{{"index", shot.index}}, e);
    return;
  }
  const std::uint64_t seq = next_seq_++;

  std::string stem = shot.file_stem;
  if (!safeComponent(stem) || stem.find("..") != std::string::npos) {
    char buf[16];
    std::snprintf(buf, sizeof buf, "%02d_shot", shot.index);
    spdlog::warn("storage: take {}: bad file stem \"{}\", using {}", take_id_, stem, buf);
    stem = buf;
  }

  // A re-shoot of the same protocol index gets _r1, _r2, ...; the loop also
  // guards against any other clash so no file is ever overwritten.
  int k = occurrences_[shot.index];
  std::vector<std::string> files(shot.frames.size());
  for (;; ++k) {
    const std::string suffix = k == 0 ? "" : "_r" + std::to_string(k);
    std::set<std::string> mine;
    bool clash = false;
    for (std::size_t i = 0; i < shot.frames.size(); ++i) {
      files[i] = "frames/" + shot.frames[i].camera + "/" + stem + suffix + "." + ext_;
      if (used_files_.count(files[i]) || !mine.insert(files[i]).second) clash = true;
    }
    if (!clash) break;
  }
  occurrences_[shot.index] = k + 1;
  used_files_.insert(files.begin(), files.end());

  Pending p;
  p.entry = json{{"index", shot.index},
                 {"pattern", shot.pattern},
                 {"polarization", shot.polarization},
                 {"trigger_time_ns", shot.trigger_time_ns}};
  if (shot.timing.is_object()) {
    for (auto it = shot.timing.begin(); it != shot.timing.end(); ++it) {
      if (it.key() == "trigger_time_ns" && shot.trigger_time_ns == 0) {
        p.entry["trigger_time_ns"] = it.value();
      } else if (!kReservedShotKeys.count(it.key())) {
        p.entry[it.key()] = it.value();
      }
    }
  }
  p.on_stored = std::move(on_stored);
  p.remaining = static_cast<int>(shot.frames.size());
  p.written.assign(shot.frames.size(), false);
  std::vector<std::size_t> to_write;
  for (std::size_t i = 0; i < shot.frames.size(); ++i) {
    const auto& f = shot.frames[i];
    json fe = {{"camera", f.camera},
               {"file", files[i]},
               {"timestamp_ns", f.timestamp_ns},
               {"sequence", f.sequence},
               {"bytes", 0}};
    if (f.status == drivers::FrameStatus::Corrupt) fe["status"] = "corrupt";
    p.frames.push_back(std::move(fe));
    if (!validName(f.camera)) {
      // Not written: its path would leave frames/.
      if (!p.error) {
        p.error = paramError("camera", "invalid_name",
                             "frame of shot " + std::to_string(shot.index) + " names camera \"" +
                                 f.camera + "\", not a valid directory name");
      }
      --p.remaining;
      continue;
    }
    to_write.push_back(i);
  }
  pending_.emplace(seq, std::move(p));

  // Directories of cameras not listed in the take header.
  std::vector<fs::path> new_dirs;
  for (std::size_t i : to_write) {
    if (camera_dirs_.insert(shot.frames[i].camera).second) {
      new_dirs.push_back(dir_ / "frames" / shot.frames[i].camera);
    }
  }
  if (to_write.empty()) {
    collectReadyLocked();
    deliverLocked(lk);
    return;
  }
  lk.unlock();
  for (const auto& d : new_dirs) {
    if (Status st = makeDirectories(d); !st) spdlog::error("storage: {}", st.error().message);
  }
  for (std::size_t i : to_write) {
    const fs::path path = dir_ / files[i];
    writer_.write(std::move(shot.frames[i]), path,
                  [self = shared_from_this(), seq, i](WrittenFrame w) {
                    self->frameDone(seq, i, std::move(w));
                  });
  }
}

void RecorderState::frameDone(std::uint64_t seq, std::size_t slot, WrittenFrame w) {
  std::unique_lock<PiMutex> lk(mutex_);
  auto it = pending_.find(seq);
  if (it == pending_.end()) return;  // cannot happen: a shot leaves only when all frames are done
  Pending& p = it->second;
  if (w.error) {
    if (!p.error) p.error = std::move(w.error);
  } else {
    p.frames[slot]["bytes"] = w.bytes;
    p.written[slot] = true;
  }
  --p.remaining;
  collectReadyLocked();
  deliverLocked(lk);
}

// Moves the finished shots at the front of capture order into the manifest.
// A shot finished early waits here for the shots captured before it.
void RecorderState::collectReadyLocked() {
  while (!pending_.empty() && pending_.begin()->second.remaining == 0) {
    Pending p = std::move(pending_.begin()->second);
    pending_.erase(pending_.begin());
    json entry = std::move(p.entry);
    if (!p.error) {
      entry["frames"] = std::move(p.frames);
      json& shots = manifest_["shots"];
      for (auto& earlier : shots) {
        if (earlier.value("index", -1) == entry["index"].get<int>()) earlier["superseded"] = true;
      }
      shots.push_back(entry);
      deliveries_.push_back({std::move(entry), std::nullopt, std::move(p.on_stored)});
    } else {
      // Not a shot readers may use; the frames that did reach the disk stay
      // named here so nothing written is orphaned.
      json frames = json::array();
      for (std::size_t i = 0; i < p.frames.size(); ++i) {
        if (p.written[i]) frames.push_back(std::move(p.frames[i]));
      }
      entry["frames"] = std::move(frames);
      entry["error"] = errorJson(*p.error);
      if (!manifest_.contains("failed_shots")) manifest_["failed_shots"] = json::array();
      manifest_["failed_shots"].push_back(entry);
      if (!first_error_) first_error_ = p.error;
      deliveries_.push_back({std::move(entry), std::move(p.error), std::move(p.on_stored)});
    }
    dirty_ = true;
  }
}

// One thread at a time writes take.json and then calls back, so callbacks
// keep capture order and each comes after the manifest that names its shot.
// The others only queue work for it and return to writing frames.
void RecorderState::deliverLocked(std::unique_lock<PiMutex>& lk) {
  if (delivering_) return;
  delivering_ = true;
  deliverer_ = std::this_thread::get_id();
  while (dirty_ || !deliveries_.empty()) {
    std::string text;
    if (dirty_) {
      text = manifest_.dump(2) + "\n";
      dirty_ = false;
    }
    std::deque<Delivery> batch;
    batch.swap(deliveries_);
    lk.unlock();
    std::optional<Error> manifest_error;
    if (!text.empty()) {
      if (Status st = writeFileAtomic(dir_ / kTakeFile, text, true); !st) {
        manifest_error = std::move(st).error();
        spdlog::error("storage: take {}: {}", take_id_, manifest_error->message);
      }
    }
    for (auto& d : batch) {
      if (!d.on_stored) continue;
      const std::optional<Error>& err = d.error ? d.error : manifest_error;
      try {
        d.on_stored(d.entry, err);
      } catch (const std::exception& e) {
        spdlog::error("storage: take {}: shot callback threw: {}", take_id_, e.what());
      }
    }
    // Callbacks may own the last reference to the recorder, whose destructor
    // takes mutex_: let them go before locking again.
    batch.clear();
    lk.lock();
    if (manifest_error && !first_error_) first_error_ = manifest_error;
  }
  delivering_ = false;
  deliverer_ = std::thread::id();
  cv_.notify_all();
}

void RecorderState::mergeLocked(const json& fields, const char* what) {
  if (fields.is_null()) return;
  if (!fields.is_object()) {
    spdlog::warn("storage: take {}: {} fields are not an object; ignored", take_id_, what);
    return;
  }
  for (auto it = fields.begin(); it != fields.end(); ++it) {
    if (kReservedTakeKeys.count(it.key())) {
      spdlog::warn("storage: take {}: {} may not replace \"{}\"", take_id_, what, it.key());
      continue;
    }
    manifest_[it.key()] = it.value();
  }
}

void RecorderState::annotate(const json& fields) {
  std::lock_guard<PiMutex> g(mutex_);
  mergeLocked(fields, "annotate");
}

Status RecorderState::addAttachment(const std::string& rel, const std::string& bytes) {
  auto path = attachmentPath(dir_, rel);
  if (!path) return std::move(path).error();
  if (Status st = makeDirectories(path->parent_path()); !st) return st;
  if (Status st = writeFileAtomic(*path, bytes, true); !st) return st;
  std::lock_guard<PiMutex> g(mutex_);
  if (!manifest_.contains("attachments")) manifest_["attachments"] = json::array();
  const std::string file = path->lexically_relative(dir_).generic_string();
  json& list = manifest_["attachments"];
  for (auto& a : list) {
    if (str(a, "file") == file) {
      a["bytes"] = bytes.size();  // replaced atomically; keep one entry
      return {};
    }
  }
  list.push_back({{"file", file}, {"bytes", bytes.size()}});
  return {};
}

Status RecorderState::finish(const std::string& status, const json& fields) {
  if (!validStatus(status)) {
    return paramError("status", "invalid",
                      "take status \"" + status + "\" is not complete, failed, aborted or interrupted");
  }
  std::unique_lock<PiMutex> lk(mutex_);
  if (finishing_) {
    return makeError(ErrorCode::NotAllowed, "take_finished", "take " + take_id_ + " already finished");
  }
  if (delivering_ && deliverer_ == std::this_thread::get_id()) {
    // Waiting here would wait for this very thread. The take stays
    // "capturing" and the next init() marks it interrupted.
    return makeError(ErrorCode::Internal, "in_callback",
                     "take " + take_id_ + " cannot finish from its own shot callback");
  }
  finishing_ = true;
  // Frames still queued in the writer complete here; nothing is dropped.
  cv_.wait(lk, [this] { return pending_.empty() && !delivering_ && deliveries_.empty(); });
  mergeLocked(fields, "finish");
  manifest_["status"] = status;
  manifest_["ended_at"] = utcNow();
  if (first_error_) manifest_["storage_error"] = errorJson(*first_error_);
  std::string text = manifest_.dump(2) + "\n";
  finished_ = true;
  const std::optional<Error> earlier = first_error_;
  lk.unlock();

  // The room held since beginTake is for exactly these two rewrites.
  releaseReserve(dir_);
  Status written = writeFileAtomic(dir_ / kTakeFile, text, true);
  if (!written) {
    // Whatever the take achieved, a take whose manifest cannot say so did
    // not complete: try once more, smaller if need be, as failed with the
    // write error, so take.json, session.json and capture.wait agree.
    spdlog::error("storage: take {}: final manifest not written: {}", take_id_, written.error().message);
    lk.lock();
    if (manifest_["status"] == "complete") manifest_["status"] = "failed";
    if (!manifest_.contains("error") || !manifest_["error"].is_object())
      manifest_["error"] = {{"reason", written.error().reason},
                            {"message", "final take.json not written: " + written.error().message},
                            {"device", ""}};
    manifest_["storage_error"] = errorJson(written.error());
    text = manifest_.dump() + "\n";
    lk.unlock();
    if (Status again = writeFileAtomic(dir_ / kTakeFile, text, true); !again)
      spdlog::error("storage: take {}: failed manifest not written either: {}", take_id_, again.error().message);
  }
  json final_error;
  std::string final_status;
  {
    std::lock_guard<PiMutex> g(mutex_);
    final_status = str(manifest_, "status");
    final_error = manifest_.contains("error") && manifest_["error"].is_object() ? manifest_["error"] : json();
  }
  Status recorded = store_->setTakeStatus(session_id_, session_dir_, take_id_, final_status, true, final_error);
  if (earlier) return *earlier;
  if (!written) return written;
  if (!recorded) return recorded;
  return {};
}

class TakeRecorderImpl final : public TakeRecorder {
 public:
  explicit TakeRecorderImpl(std::shared_ptr<RecorderState> state) : state_(std::move(state)) {}
  ~TakeRecorderImpl() override {
    if (!state_->finished()) {
      spdlog::warn("storage: take {} ended without finish(); marking it interrupted",
                   state_->takeId());
      Status st = state_->finish("interrupted", json::object());
      if (!st) spdlog::error("storage: take {}: {}", state_->takeId(), st.error().message);
    }
  }
  TakeRecorderImpl(const TakeRecorderImpl&) = delete;
  TakeRecorderImpl& operator=(const TakeRecorderImpl&) = delete;

  const std::string& takeId() const override { return state_->takeId(); }
  const fs::path& path() const override { return state_->dir(); }
  void addShot(ShotIn&& shot, ShotStored on_stored) override {
    state_->addShot(std::move(shot), std::move(on_stored));
  }
  Status addAttachment(const std::string& rel, const std::string& bytes) override {
    return state_->addAttachment(rel, bytes);
  }
  void annotate(const nlohmann::json& fields) override { state_->annotate(fields); }
  Status finish(const std::string& status, const nlohmann::json& fields) override {
    return state_->finish(status, fields);
  }
  nlohmann::json manifest() const override { return state_->manifest(); }

 private:
  std::shared_ptr<RecorderState> state_;
};

}  // namespace

// ---------------------------------------------------------------------------

SessionStore::SessionStore(fs::path root, FrameWriter& writer)
    : root_([&] {
        std::error_code ec;
        fs::path abs = fs::absolute(root, ec);
        return (ec ? root : abs).lexically_normal();
      }()),
      writer_(writer),
      impl_(std::make_shared<Impl>(root_)) {}

SessionStore::~SessionStore() {
  if (lock_fd_ >= 0) ::close(lock_fd_);  // releases the lock
}

namespace {

// A POSIX record lock (fcntl F_SETLK) on <root>/polarigd.lock: held by the
// process, released by the kernel when it dies (kill -9 included), so a
// lock file left behind never blocks the next daemon. The file keeps the
// holder's pid for the message a second daemon prints.
Result<int> lockRoot(const fs::path& root) {
  const fs::path file = root / kLockFile;
  const int fd = ::open(file.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, fileModes().file);
  if (fd < 0)
    return makeError(ErrorCode::Storage, errno == ENOSPC ? "disk_full" : "io_error",
                     "cannot open the storage lock " + file.string() + ": " + std::strerror(errno));
  struct flock fl {};
  fl.l_type = F_WRLCK;
  fl.l_whence = SEEK_SET;
  if (::fcntl(fd, F_SETLK, &fl) != 0) {
    const int err = errno;
    struct flock who {};
    who.l_type = F_WRLCK;
    who.l_whence = SEEK_SET;
    std::string holder = "another process";
    if (::fcntl(fd, F_GETLK, &who) == 0 && who.l_type != F_UNLCK) holder = "process " + std::to_string(who.l_pid);
    ::close(fd);
    if (err == EACCES || err == EAGAIN)
      return makeError(ErrorCode::NotAllowed, "storage_locked",
                       "storage root " + root.string() + " is in use by " + holder + " (lock " + file.string() +
                           "); one polarigd per storage root");
    return makeError(ErrorCode::Storage, "io_error", "cannot lock " + file.string() + ": " + std::strerror(err));
  }
  const std::string pid = std::to_string(::getpid()) + "\n";
  if (::ftruncate(fd, 0) != 0 || ::pwrite(fd, pid.data(), pid.size(), 0) < 0)
    spdlog::warn("storage: cannot write the pid into {}: {}", file.string(), std::strerror(errno));
  return fd;
}

std::size_t protocolShots(const TakeHeader& header) {
  if (!header.protocol.is_object()) return 0;
  auto it = header.protocol.find("shots");
  return it != header.protocol.end() && it->is_array() ? it->size() : 0;
}

std::uint64_t frameBytes(const json& camera, FrameFormat format) {
  const auto num = [&](const char* key, std::uint64_t dflt) -> std::uint64_t {
    auto it = camera.find(key);
    return it != camera.end() && it->is_number() && it->get<double>() > 0 ? it->get<std::uint64_t>() : dflt;
  };
  const std::uint64_t pixels = num("width", 0) * num("height", 0);
  const bool wide = num("bit_depth", 16) > 8;
  switch (format) {
    case FrameFormat::Pgm: return 32 + pixels * (wide ? 2 : 1);
    // Stored 16-bit; zlib's worst case adds under 0.1 % to raw data.
    case FrameFormat::Png: return 4096 + pixels * 2 + pixels * 2 / 500;
    case FrameFormat::Tiff: return 4096 + pixels * 2;
  }
  return pixels * 2;
}

}  // namespace

Status SessionStore::init() {
  const std::string what = "storage root " + root_.string() + " is not writable";
  if (Status st = makeDirectories(root_); !st) return storageContext(std::move(st).error(), what);
  if (!isDir(root_)) {
    return makeError(ErrorCode::Storage, "io_error", what + ": not a directory");
  }
  // Before anything under the root is changed: recovery must never rewrite
  // the takes of a daemon that is still running.
  if (lock_fd_ < 0) {
    auto fd = lockRoot(root_);
    if (!fd) return std::move(fd).error();
    lock_fd_ = fd.value();
  }
  // Proves we can create, write and rename here (root ignores permissions,
  // but not a read-only mount or a full disk).
  const fs::path probe = root_ / ".polarig-write-probe";
  if (Status st = writeFileAtomic(probe, "polarig\n", true); !st) {
    return storageContext(std::move(st).error(), what);
  }
  std::error_code ec;
  fs::remove(probe, ec);

  std::lock_guard<std::mutex> g(impl_->mutex);
  int recovered = 0;
  awaiting_qc_.clear();
  for (const auto& subject : subdirs(root_)) {
    for (const auto& session : subdirs(subject)) {
      if (impl_->open && impl_->open->info.path == session) continue;
      std::error_code ec2;
      if (!fs::exists(session / kSessionFile, ec2)) continue;
      removeDeadTemporaries(session);
      impl_->recoverSession(session, recovered, awaiting_qc_);
    }
  }
  if (recovered > 0) spdlog::warn("storage: {} interrupted take(s) recovered", recovered);
  if (!awaiting_qc_.empty())
    spdlog::warn("storage: {} complete take(s) whose reconstruction never ended", awaiting_qc_.size());
  return {};
}

std::uint64_t SessionStore::takeBytesNeeded(const TakeHeader& header) const {
  const std::size_t shots = protocolShots(header);
  const std::size_t cameras = header.cameras.is_array() ? header.cameras.size() : 0;
  std::uint64_t per_shot = 0;
  if (header.cameras.is_array())
    for (const auto& c : header.cameras)
      if (c.is_object()) per_shot += frameBytes(c, writer_.options().format);
  const std::uint64_t frames = per_shot * shots;
  const std::size_t fixed = header.protocol.dump().size() + header.leds.dump().size() +
                            header.cameras.dump().size() + header.plan.dump().size() + header.extra.dump().size();
  return frames + frames / 4 + manifestReserveBytes(shots, cameras, fixed) + kTakeSlackBytes;
}

Result<SessionInfo> SessionStore::openSession(const std::string& subject, const json& meta) {
  std::lock_guard<std::mutex> g(impl_->mutex);
  if (impl_->open) {
    return makeError(ErrorCode::NotAllowed, "session_open",
                     "session " + impl_->open->info.session_id + " is open; close it first");
  }
  if (!validName(subject)) {
    return paramError("subject", "invalid_name",
                      "subject \"" + subject +
                          "\" must be 1-64 of A-Z a-z 0-9 . _ - and not start with . or -");
  }
  if (!meta.is_null() && !meta.is_object()) {
    return paramError("meta", "wrong_type", "session metadata must be an object");
  }
  const std::string id = impl_->newSessionId();
  const fs::path dir = root_ / subject / id;
  json m = json::object();
  if (meta.is_object()) {
    for (auto it = meta.begin(); it != meta.end(); ++it) {
      if (!kReservedSessionKeys.count(it.key())) m[it.key()] = it.value();
    }
  }
  m["format"] = kSessionFormat;
  m["session_id"] = id;
  m["subject"] = subject;
  if (!m.contains("operator") || !m["operator"].is_string()) m["operator"] = "";
  if (!m.contains("notes") || !m["notes"].is_string()) m["notes"] = "";
  m["opened_at"] = utcNow();
  m["closed_at"] = nullptr;
  m["closed"] = false;
  m["takes"] = json::array();

  std::error_code ec;
  const bool subject_existed = fs::exists(root_ / subject, ec);
  if (Status st = makeDirectories(dir); !st) return std::move(st).error();
  if (Status st = writeJson(dir / kSessionFile, m); !st) {
    fs::remove(dir, ec);  // leave nothing half-made
    if (!subject_existed) fs::remove(root_ / subject, ec);
    return std::move(st).error();
  }
  Impl::Open open;
  open.info = infoFrom(m, dir);
  open.manifest = std::move(m);
  impl_->open = std::move(open);
  spdlog::info("storage: session {} opened at {}", id, dir.string());
  return impl_->open->info;
}

Result<SessionInfo> SessionStore::closeSession() {
  std::lock_guard<std::mutex> g(impl_->mutex);
  if (!impl_->open) return makeError(ErrorCode::NotAllowed, "no_session", "no session is open");
  if (impl_->open->recording > 0) {
    return makeError(ErrorCode::NotAllowed, "busy",
                     "a take of session " + impl_->open->info.session_id +
                         " is still recording; wait for it to end");
  }
  json& m = impl_->open->manifest;
  m["closed"] = true;
  m["closed_at"] = utcNow();
  if (Status st = impl_->writeOpenLocked(); !st) {
    m["closed"] = false;
    m["closed_at"] = nullptr;
    return std::move(st).error();
  }
  SessionInfo info = infoFrom(m, impl_->open->info.path);
  impl_->open.reset();
  spdlog::info("storage: session {} closed ({} takes)", info.session_id, info.takes);
  return info;
}

std::optional<SessionInfo> SessionStore::current() const {
  std::lock_guard<std::mutex> g(impl_->mutex);
  if (!impl_->open) return std::nullopt;
  return infoFrom(impl_->open->manifest, impl_->open->info.path);
}

Result<json> SessionStore::sessionManifest(const std::optional<std::string>& session_id) const {
  std::lock_guard<std::mutex> g(impl_->mutex);
  if (!session_id) {
    if (!impl_->open) return makeError(ErrorCode::NotAllowed, "no_session", "no session is open");
    return impl_->open->manifest;
  }
  if (impl_->open && impl_->open->info.session_id == *session_id) return impl_->open->manifest;
  const auto missing = makeError(ErrorCode::NotFound, "no_such_session",
                                 "no session " + *session_id + " under " + root_.string());
  if (!validName(*session_id)) return missing;
  for (const auto& subject : subdirs(root_)) {
    const fs::path file = subject / *session_id / kSessionFile;
    std::error_code ec;
    if (fs::exists(file, ec)) return readJson(file);
  }
  return missing;
}

std::vector<SessionInfo> SessionStore::listSessions(const std::optional<std::string>& subject) const {
  std::lock_guard<std::mutex> g(impl_->mutex);
  std::vector<SessionInfo> out;
  for (const auto& [m, dir] : impl_->scanSessions(subject)) out.push_back(infoFrom(m, dir));
  return out;
}

Result<fs::path> SessionStore::takePath(const std::string& take_id) const {
  std::lock_guard<std::mutex> g(impl_->mutex);
  const auto missing =
      makeError(ErrorCode::NotFound, "no_such_take", "no take " + take_id + " under " + root_.string());
  if (!validName(take_id)) return missing;
  if (impl_->open) {
    for (const auto& t : impl_->open->manifest["takes"]) {
      if (str(t, "take_id") == take_id) return impl_->open->info.path / "takes" / take_id;
    }
  }
  auto sessions = impl_->scanSessions(std::nullopt);
  for (auto it = sessions.rbegin(); it != sessions.rend(); ++it) {
    const fs::path p = it->second / "takes" / take_id;
    std::error_code ec;
    if (fs::exists(p / kTakeFile, ec)) return p;
  }
  return missing;
}

Result<std::unique_ptr<TakeRecorder>> SessionStore::beginTake(const TakeHeader& header) {
  std::lock_guard<std::mutex> g(impl_->mutex);
  if (!impl_->open) return makeError(ErrorCode::NotAllowed, "no_session", "no session is open");
  if (!validName(header.expression)) {
    return paramError("expression", "invalid_name",
                      "expression \"" + header.expression +
                          "\" must be 1-64 of A-Z a-z 0-9 . _ - and not start with . or -");
  }
  std::vector<std::string> cameras;
  if (header.cameras.is_array()) {
    for (const auto& c : header.cameras) {
      const std::string id = c.is_object() ? str(c, "id") : std::string();
      if (!validName(id)) {
        return paramError("cameras", "invalid_name",
                          "camera id \"" + id + "\" is not a valid directory name");
      }
      cameras.push_back(id);
    }
  }
  auto& open = *impl_->open;
  const fs::path session_dir = open.info.path;
  json& takes = open.manifest["takes"];
  // NNN counts the takes in the session; a directory left by a crash before
  // session.json named it is skipped rather than reused.
  std::string take_id;
  fs::path dir;
  for (std::size_t n = takes.size() + 1;; ++n) {
    char num[16];
    std::snprintf(num, sizeof num, "%03zu", n);
    take_id = std::string(num) + "-" + header.expression;
    dir = session_dir / "takes" / take_id;
    std::error_code ec;
    if (!fs::exists(dir, ec)) break;
  }

  // Room for the whole take before anything is made, so a take never fires
  // shots that cannot be stored.
  const std::uint64_t needed = takeBytesNeeded(header);
  struct statvfs vfs {};
  if (::statvfs(session_dir.c_str(), &vfs) == 0) {
    const std::uint64_t free_bytes = static_cast<std::uint64_t>(vfs.f_bavail) * vfs.f_frsize;
    if (free_bytes < needed) {
      Error e = makeError(ErrorCode::Storage, "disk_full",
                          "take needs " + std::to_string(needed) + " bytes on " + session_dir.string() + ", " +
                              std::to_string(free_bytes) + " free; free space or use another storage root");
      spdlog::error("storage: take refused: {}", e.message);
      return e;
    }
  } else {
    spdlog::warn("storage: cannot read free space of {}: {}", session_dir.string(), std::strerror(errno));
  }

  for (const auto& cam : cameras) {
    if (Status st = makeDirectories(dir / "frames" / cam); !st) return std::move(st).error();
  }
  if (cameras.empty()) {
    if (Status st = makeDirectories(dir / "frames"); !st) return std::move(st).error();
  }

  json m = json::object();
  if (header.extra.is_object()) {
    for (auto it = header.extra.begin(); it != header.extra.end(); ++it) {
      if (!kReservedTakeKeys.count(it.key())) m[it.key()] = it.value();
    }
  }
  m["format"] = kTakeFormat;
  m["take_id"] = take_id;
  m["expression"] = header.expression;
  m["session_id"] = open.info.session_id;
  m["subject"] = open.info.subject;
  m["status"] = "capturing";
  m["protocol"] = header.protocol;
  m["leds"] = header.leds.is_null() ? json::array() : header.leds;
  m["cameras"] = header.cameras.is_null() ? json::array() : header.cameras;
  m["plan"] = header.plan;
  m["started_at"] = utcNow();
  m["ended_at"] = nullptr;
  m["shots"] = json::array();
  if (Status st = writeJson(dir / kTakeFile, m); !st) return std::move(st).error();
  makeReserve(dir / kReserveFile,
              manifestReserveBytes(protocolShots(header), cameras.size(),
                                   m.dump().size() + open.manifest.dump().size()));

  takes.push_back({{"take_id", take_id},
                   {"expression", header.expression},
                   {"status", "capturing"},
                   {"path", "takes/" + take_id}});
  if (Status st = impl_->writeOpenLocked(); !st) {
    takes.erase(takes.size() - 1);
    releaseReserve(dir);
    return std::move(st).error();
  }
  open.info.takes = static_cast<int>(takes.size());
  ++open.recording;

  auto state = std::make_shared<RecorderState>(writer_, impl_, take_id, open.info.session_id, dir,
                                               session_dir, std::move(m), cameras);
  std::unique_ptr<TakeRecorder> rec = std::make_unique<TakeRecorderImpl>(std::move(state));
  spdlog::info("storage: take {} started at {}", take_id, dir.string());
  return rec;
}

Status SessionStore::takeEnded(const std::string& take_id, const std::string& status) {
  std::string session_id;
  fs::path dir;
  {
    std::lock_guard<std::mutex> g(impl_->mutex);
    if (!impl_->open) return makeError(ErrorCode::NotAllowed, "no_session", "no session is open");
    session_id = impl_->open->info.session_id;
    dir = impl_->open->info.path;
  }
  if (!validStatus(status)) {
    return paramError("status", "invalid", "take status \"" + status + "\" is not a final status");
  }
  return impl_->setTakeStatus(session_id, dir, take_id, status, false);
}

Status SessionStore::setTakeQc(const fs::path& take_dir, const json& qc) {
  // One writer of ended takes' manifests at a time (init's recovery and
  // session bookkeeping take the same lock).
  std::lock_guard<std::mutex> g(impl_->mutex);
  const fs::path file = take_dir / kTakeFile;
  std::error_code ec;
  if (!fs::exists(file, ec))
    return makeError(ErrorCode::NotFound, "no_such_take", file.string() + ": no take manifest");
  auto m = readJson(file);
  if (!m) return std::move(m).error();
  json manifest = std::move(m).value();
  manifest["qc"] = qc;
  return writeJson(file, manifest);
}

}  // namespace polarig::storage
