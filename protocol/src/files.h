// What /files and / serve (internal, no networking): the path rules, the
// content types, the validators (ETag, Last-Modified) and the image
// previews. Runs on the file workers, never on the I/O thread.
// Thread-safety: reentrant.
#pragma once

#include <cstdint>
#include <filesystem>
#include <optional>
#include <string>
#include <string_view>

namespace polarig::protocol::detail {

// A path under a root, or the HTTP status that refuses it (400 bad encoding,
// 404 anything else: outside the root, a dot component, a symlink out of
// the root, not a regular file, missing) and a short reason for the body.
struct Resolved {
  int status = 200;
  std::string reason;
  std::filesystem::path file;  // canonical, under the canonical root
  std::uint64_t size = 0;
  std::int64_t mtime_ns = 0;
};
// `encoded` is the URL path below the prefix ("emily/2026.../take.json"),
// still percent-encoded, without the query. Every component is decoded on
// its own: an encoded '/' or NUL is a 400; an empty component (a leading or
// doubled '/', i.e. an absolute path) and any component starting with '.'
// ("..", ".git", ".hidden") are 404, before and after symlinks are resolved.
Resolved resolveUnder(const std::filesystem::path& root, std::string_view encoded);

// "text/html; charset=utf-8" ...; application/octet-stream when unknown.
std::string contentTypeFor(const std::filesystem::path& file);

// A strong validator from size and mtime (and the preview variant, if any).
std::string etagFor(const Resolved& r, std::string_view variant = {});
// IMF-fixdate, e.g. "Thu, 17 Dec 2026 10:45:00 GMT".
std::string httpDate(std::int64_t unix_ns);
// Unix seconds of an IMF-fixdate, or nullopt.
std::optional<std::int64_t> parseHttpDate(std::string_view text);

// The value of `name` in a query string ("preview=png&size=256"),
// percent-decoded, or nullopt.
std::optional<std::string> queryParam(std::string_view query, std::string_view name);
// A cookie's value from a Cookie header, or nullopt.
std::optional<std::string> cookieValue(std::string_view header, std::string_view name);
std::optional<std::string> percentDecode(std::string_view s);

// An 8-bit preview of an image file, the long side at most `size` pixels
// (never enlarged). 16-bit samples are scaled by the PGM's maxval (65535 for
// other formats) to 0..255. `format` is "png" or "jpeg". An error text when
// the file is not an image OpenCV reads.
struct Preview {
  std::string bytes;  // the encoded image; empty on error
  std::string error;
};
Preview makePreview(const std::filesystem::path& file, std::string_view format, int size);

// makePreview through a process-wide cache keyed by file and validator
// (`etag`): N viewers of one shot cost one decode and encode, not N. A
// request for a preview being made waits for it. At most kPreviewCacheEntries
// previews are kept, least recently used first out. Thread-safety: thread-safe.
inline constexpr std::size_t kPreviewCacheEntries = 256;
Preview cachedPreview(const std::filesystem::path& file, const std::string& etag, std::string_view format, int size);

// Sets the calling thread's nice value (Linux: per thread). Returns 0, or
// the errno of the refusal (raising priority needs CAP_SYS_NICE or RLIMIT_NICE).
int setThisThreadNice(int nice);

// Lowers the calling thread's CPU priority to nice 10, once per thread: the
// file workers must not take CPU from capture on a busy host.
void lowerThisThreadPriority();

}  // namespace polarig::protocol::detail
