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

#include "polarig/common/result.h"
#include "polarig/storage/frame_writer.h"

namespace polarig::storage {

struct SessionInfo {
  std::string session_id;   // "20261212-143800-emily" style, unique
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
  nlohmann::json extra = nlohmann::json::object();  // provenance etc.
};

// One take being recorded. Shots are added as the sequencer captures them;
// their frames are written by the FrameWriter and the manifest is rewritten
// once all frames of a shot are on disk, so it never names an incomplete frame.
class TakeRecorder {
 public:
  struct FrameIn {
    drivers::Frame frame;
  };
  struct ShotIn {
    int index = 0;
    std::string pattern;       // wire name
    std::string polarization;  // "cross" | "parallel"
    std::string file_stem;     // "03_xm_cross"
    nlohmann::json timing;     // planned/actual/trigger/skew, stored as given
    std::vector<drivers::Frame> frames;
  };
  // Called on a writer thread once a shot's frames are all on disk and the
  // manifest names them: the shot's manifest entry (with file paths).
  using ShotStored = std::function<void(const nlohmann::json& shot_entry, const std::optional<Error>& error)>;

  virtual ~TakeRecorder() = default;
  virtual const std::string& takeId() const = 0;
  virtual const std::filesystem::path& path() const = 0;
  virtual void addShot(ShotIn&& shot, ShotStored on_stored) = 0;
  // Adds a file under the take directory (e.g. a sim camera's truth/), atomically.
  virtual Status addAttachment(const std::string& relative_path, const std::string& bytes) = 0;
  // Merges fields into the manifest (e.g. "timing", "qc") at the next rewrite.
  virtual void annotate(const nlohmann::json& fields) = 0;
  // Waits for all frames, then writes the final manifest with `status`.
  virtual Status finish(const std::string& status, const nlohmann::json& fields) = 0;
  virtual nlohmann::json manifest() const = 0;
};

class SessionStore {
 public:
  SessionStore(std::filesystem::path root, FrameWriter& writer);

  // Checks that the root exists (creating it) and is writable; marks any take
  // left "capturing" by a killed daemon as "interrupted".
  Status init();
  const std::filesystem::path& root() const { return root_; }

  Result<SessionInfo> openSession(const std::string& subject, const nlohmann::json& meta);
  Result<SessionInfo> closeSession();
  std::optional<SessionInfo> current() const;
  Result<nlohmann::json> sessionManifest(const std::optional<std::string>& session_id) const;
  std::vector<SessionInfo> listSessions(const std::optional<std::string>& subject) const;
  // Path of a take of the open (or any) session, for capture.wait results.
  Result<std::filesystem::path> takePath(const std::string& take_id) const;

  // Creates takes/<NNN-expression>/ in the open session and its first manifest.
  Result<std::unique_ptr<TakeRecorder>> beginTake(const TakeHeader& header);
  // Records a take's final status in the session manifest.
  Status takeEnded(const std::string& take_id, const std::string& status);

 private:
  struct Impl;
  std::filesystem::path root_;
  FrameWriter& writer_;
  std::shared_ptr<Impl> impl_;
};

}  // namespace polarig::storage
