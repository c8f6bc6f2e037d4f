// Durable file writes: write under a temporary name, flush to disk, rename into
// place, sync the directory. A reader never sees a half-written file.
// Thread-safety: reentrant.
#pragma once

#include <filesystem>
#include <string>
#include <string_view>

#include "polarig/common/result.h"

namespace polarig {

// Writes `bytes` to `path` atomically. Storage errors name the path; ENOSPC
// gives reason "disk_full", anything else "io_error".
Status writeFileAtomic(const std::filesystem::path& path, std::string_view bytes,
                       bool sync = true);

// Writes [header, body] atomically without joining them in memory first.
Status writeFileAtomic2(const std::filesystem::path& path, std::string_view header,
                        std::string_view body, bool sync = true);

Status syncDirectory(const std::filesystem::path& dir);

// Creates `dir` and its parents; errors are Storage errors naming the path.
Status makeDirectories(const std::filesystem::path& dir);

Result<std::string> readFile(const std::filesystem::path& path);

// Subject and expression names (PROTOCOL.md "Names"): 1-64 of [A-Za-z0-9._-],
// not starting with '.' or '-'.
bool isValidName(std::string_view name);

}  // namespace polarig
