// The on-disk layout of SESSION_FORMAT.md: sessions, takes and their manifests.
// Every manifest is rewritten atomically (write, flush, rename, sync dir).
// Thread-safety: thread-safe.
#pragma once

#include <filesystem>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "polarig/common/clock.h"
#include "polarig/common/result.h"
#include "polarig/storage/frame_writer.h"

namespace polarig::storage {

struct SessionInfo {
  // "<UTC open time>Z-<4 hex>", e.g. "20261212T143800Z-3f2a": sorts by the
  // second it was opened; the random suffix keeps ids unique across subjects,
  // daemon runs and sessions opened within the same second.
  std::string session_id;
  std::string subject;
  std::filesystem::path path;  // absolute
  int takes = 0;
  bool closed = false;
};

// The fixed part of a take manifest, known when the take starts.
struct TakeHeader {
  std::string expression;
  nlohmann::json protocol;   // {name, shots: [{pattern, polarization}]}
  nlohmann::json leds;       // [[x, y, z], ...]
  nlohmann::json cameras;    // [{id, width, height, pixel_format, bit_depth, ...}]
  nlohmann::json plan;       // Plan::toJson()
  // Merged into take.json's top level (provenance etc.); cannot replace the
  // fields this module owns (format, take_id, status, shots, ...).
  nlohmann::json extra = nlohmann::json::object();
};

// One take being recorded. Shots are added as the sequencer captures them;
// their frames are written by the FrameWriter and the manifest is rewritten
// once all frames of a shot are on disk, so it never names an incomplete frame.
// Shot entries appear in take.json in the order addShot was called (capture
// order), whatever order the writer threads finish in.
// Thread-safety: thread-safe. The FrameWriter must outlive the recorder.
// A recorder destroyed without finish() finishes as "interrupted".
class TakeRecorder {
 public:
  struct ShotIn {
    int index = 0;             // protocol index
    std::string pattern;       // wire name
    std::string polarization;  // "cross" | "parallel"
    std::string file_stem;     // "03_xm_cross"
    TimeNs trigger_time_ns = 0;  // when the trigger fired (monotonic clock)
    // Stored in the shot entry as given, key by key (e.g. planned_offset_ns,
    // trigger_deadline_ns, skew_ns, attempt). Keys this module owns (index,
    // pattern, polarization, frames, superseded) are ignored; a
    // "trigger_time_ns" here is used when the field above is 0.
    nlohmann::json timing = nlohmann::json::object();
    std::vector<drivers::Frame> frames;
  };
  // Called on a writer thread once a shot's frames are all on disk and the
  // manifest naming them has been rewritten: the shot's manifest entry (with
  // file paths). On a frame write error the entry is not added to "shots"
  // (it goes to "failed_shots", naming only the frames that were written) and
  // `error` says why; the same happens, with the entry kept, if rewriting
  // take.json failed. Calls arrive in capture order, one at a time. A
  // callback must not call finish() (it would wait for itself).
  using ShotStored =
      std::function<void(const nlohmann::json& shot_entry, const std::optional<Error>& error)>;

  virtual ~TakeRecorder() = default;
  virtual const std::string& takeId() const = 0;
  virtual const std::filesystem::path& path() const = 0;  // absolute take directory
  // Never blocks on disk. A protocol index stored a second time (a re-shoot)
  // gets file names with "_r1", "_r2", ... and the earlier entry is marked
  // "superseded": true; no file is ever overwritten.
  virtual void addShot(ShotIn&& shot, ShotStored on_stored) = 0;
  // Adds a file under the take directory (e.g. a sim camera's truth/),
  // atomically, creating parent directories. Paths that are absolute, contain
  // "..", or name take.json or anything under frames/ are refused
  // (InvalidParams). Listed in take.json "attachments" from the next rewrite.
  virtual Status addAttachment(const std::string& relative_path, const std::string& bytes) = 0;
  // Merges fields (top-level keys replace) into the manifest at the next rewrite.
  virtual void annotate(const nlohmann::json& fields) = 0;
  // Waits for this take's frames, merges `fields`, writes the final manifest
  // with `status` (complete | failed | aborted | interrupted) and ended_at,
  // and records the status in session.json. Returns the first storage error
  // of the take (a frame or manifest write), if any, after writing all it can.
  virtual Status finish(const std::string& status, const nlohmann::json& fields) = 0;
  virtual nlohmann::json manifest() const = 0;
};

// Thread-safety: thread-safe.
class SessionStore {
 public:
  SessionStore(std::filesystem::path root, FrameWriter& writer);  // root made absolute

  // Checks that the root exists (creating it) and is writable (a Storage error
  // naming the root otherwise), and takes the root for this process: a POSIX
  // record lock on <root>/polarigd.lock, held until the store is destroyed
  // (NotAllowed "storage_locked", naming the holder's pid, if another
  // process holds it; nothing is touched then). Then recovers what a killed
  // daemon left (docs/session-format.md, "Crash recovery"): a take left
  // "capturing" ends with the status and error session.json recorded for it,
  // else "interrupted"; frames on disk that its manifest does not name are
  // listed in "unlisted_frames"; temporary files of dead processes, space
  // reserves and reconstruction temporaries (recon/.<camera>.tmp-*) are
  // removed; sessions left open are closed. Complete takes whose qc is still
  // "pending" are listed by takesAwaitingQc() for the caller to resolve.
  Status init();
  // Complete takes found by init() with qc {"state": "pending"}: their
  // reconstruction never ended. The caller re-queues each or marks it
  // skipped (setTakeQc); until then capture.wait reports pending.
  struct TakeRef {
    std::string take_id;
    std::filesystem::path dir;
  };
  const std::vector<TakeRef>& takesAwaitingQc() const { return awaiting_qc_; }
  const std::filesystem::path& root() const { return root_; }

  // meta: {operator?, notes?, ...}; other keys are stored too. NotAllowed
  // "session_open" if one is open; InvalidParams "invalid_name" (field
  // "subject") for a bad subject, with nothing created.
  Result<SessionInfo> openSession(const std::string& subject, const nlohmann::json& meta);
  // NotAllowed "no_session"; NotAllowed "busy" while one of its takes records.
  Result<SessionInfo> closeSession();
  std::optional<SessionInfo> current() const;
  // session.json of the named session (from disk if not open), or of the open
  // one when no id is given. NotFound "no_such_session"; NotAllowed
  // "no_session" when no id is given and none is open.
  Result<nlohmann::json> sessionManifest(const std::optional<std::string>& session_id) const;
  // Every session on disk (earlier daemon runs included), oldest first.
  std::vector<SessionInfo> listSessions(const std::optional<std::string>& subject) const;
  // Path of a take of the open session or else of the most recent session
  // that has one of that id, for capture.wait results. NotFound "no_such_take".
  Result<std::filesystem::path> takePath(const std::string& take_id) const;

  // Creates takes/<NNN-expression>/frames/<camera>/ in the open session and
  // its first manifest. NotAllowed "no_session"; InvalidParams "invalid_name";
  // Storage "disk_full", with nothing created, when the file system holding
  // the session has less free space than takeBytesNeeded(header).
  Result<std::unique_ptr<TakeRecorder>> beginTake(const TakeHeader& header);
  // What a take needs on disk before it may start: every protocol shot's
  // frame from every camera (header.protocol.shots x header.cameras, each
  // frame at its encoded size for the writer's format: PGM exact, PNG and
  // TIFF at their uncompressed bound), plus a quarter for re-shoots, plus
  // the manifest reserve, plus kTakeSlackBytes.
  std::uint64_t takeBytesNeeded(const TakeHeader& header) const;
  static constexpr std::uint64_t kTakeSlackBytes = 16u << 20;
  // Records a take's final status in the session manifest. finish() already
  // does this; kept for callers that end a take without a recorder.
  Status takeEnded(const std::string& take_id, const std::string& status);
  // Sets the "qc" of an ended take's take.json (the reconstruction's verdict,
  // which arrives after the take). Rewritten atomically; every other field
  // is kept. NotFound when there is no take.json; Storage when unwritable.
  Status setTakeQc(const std::filesystem::path& take_dir, const nlohmann::json& qc);

  struct Impl;  // defined in session_store.cpp; public only so its take recorder can name it

 private:
  std::filesystem::path root_;
  FrameWriter& writer_;
  std::shared_ptr<Impl> impl_;
  int lock_fd_ = -1;
  std::vector<TakeRef> awaiting_qc_;

 public:
  ~SessionStore();
  SessionStore(const SessionStore&) = delete;
  SessionStore& operator=(const SessionStore&) = delete;
};

}  // namespace polarig::storage
