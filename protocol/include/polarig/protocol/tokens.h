// The tokens file of PROTOCOL.md ("Roles and tokens"): lines `<role> <token>`,
// role `operator` or `viewer`. Loaded at start (and again by the server when
// the file changes: ServerOptions::tokens_file); looked up in constant
// time per token (every entry is compared, every byte of the longer string).
// Tokens never appear in an error message or a log line.
// Thread-safety: reentrant (a loaded table is immutable).
#pragma once

#include <filesystem>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "polarig/common/result.h"

namespace polarig::protocol {

// Who a connection speaks for. kNone: a TCP or HTTP connection before
// auth.login; the Unix socket starts as kOperator (its file mode is the
// access control).
enum class Role { kNone, kViewer, kOperator };
const char* toString(Role r);  // "none", "viewer", "operator"

class Tokens {
 public:
  // Refuses (NotAllowed, reason "tokens_file_mode", naming the file) a file
  // any group or other user may read or write, one that is not a regular
  // file, and lines that are not `<role> <token>` (naming file:line, never
  // the token). Blank lines and lines starting with '#' are skipped. A token
  // is 16 to 256 printable non-space ASCII characters.
  static Result<Tokens> load(const std::filesystem::path& file);
  // From text, for tests; `source` names it in errors. No mode check.
  static Result<Tokens> parse(std::string_view text, const std::string& source);

  // The token's role, or nullopt. Constant time in the token's content:
  // every entry is compared over max(len) bytes with no early exit.
  std::optional<Role> check(std::string_view token) const;
  bool empty() const { return entries_.empty(); }
  std::size_t size() const { return entries_.size(); }

 private:
  struct Entry {
    Role role;
    std::string token;
  };
  std::vector<Entry> entries_;
};

}  // namespace polarig::protocol
