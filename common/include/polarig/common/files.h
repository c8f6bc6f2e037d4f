// Durable file writes: write under a temporary name, flush to disk, rename into
// place, sync the directory. A reader never sees a half-written file.
// Thread-safety: reentrant.
#pragma once

#include <sys/types.h>

#include <filesystem>
#include <string>
#include <string_view>

#include "polarig/common/result.h"

namespace polarig {

// Who may read what this module writes (captures are subjects' faces): the
// mode of every file and directory it creates, and their group. One policy
// per process, set once at start-up before any thread writes (polarigd:
// from the rig config's storage section); default 0640 / 0750, group unchanged.
struct FileModes {
  mode_t file = 0640;
  mode_t dir = 0750;
  gid_t group = static_cast<gid_t>(-1);  // -1: the creating process's group
};
void setFileModes(const FileModes& modes);
FileModes fileModes();

// Writes `bytes` to `path` atomically. Storage errors name the path; ENOSPC
// gives reason "disk_full", anything else "io_error".
Status writeFileAtomic(const std::filesystem::path& path, std::string_view bytes,
                       bool sync = true);

// Writes [header, body] atomically without joining them in memory first.
Status writeFileAtomic2(const std::filesystem::path& path, std::string_view header,
                        std::string_view body, bool sync = true);

Status syncDirectory(const std::filesystem::path& dir);

// Gives an existing path the policy's mode (file or dir) and group, e.g. a
// directory made by mkdtemp (0700) or a file written by a library.
Status applyFileModes(const std::filesystem::path& path, bool is_dir);

// Creates `dir` and its parents (each new one with fileModes().dir and group);
// errors are Storage errors naming the path.
Status makeDirectories(const std::filesystem::path& dir);

Result<std::string> readFile(const std::filesystem::path& path);

// Puts the finished directory `tmp` in place of `target`: an existing target
// is swapped out atomically (renameat2 RENAME_EXCHANGE; where the file system
// lacks it, moved aside first and restored on failure) and then removed.
Status replaceDirectory(const std::filesystem::path& tmp, const std::filesystem::path& target);

// Subject and expression names (PROTOCOL.md "Names"): 1-64 of [A-Za-z0-9._-],
// not starting with '.' or '-'.
bool isValidName(std::string_view name);

}  // namespace polarig
