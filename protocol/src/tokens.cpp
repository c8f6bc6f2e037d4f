#include "polarig/protocol/tokens.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace polarig::protocol {

const char* toString(Role r) {
  switch (r) {
    case Role::kNone: return "none";
    case Role::kViewer: return "viewer";
    case Role::kOperator: return "operator";
  }
  return "none";
}

namespace {

constexpr std::size_t kMinToken = 16;
constexpr std::size_t kMaxToken = 256;
constexpr std::size_t kMaxFileBytes = 1 << 20;

bool isTokenChar(char c) { return c > 0x20 && c < 0x7f; }

}  // namespace

Result<Tokens> Tokens::parse(std::string_view text, const std::string& source) {
  Tokens t;
  std::size_t line_no = 0;
  while (!text.empty()) {
    const std::size_t nl = text.find('\n');
    std::string_view line = text.substr(0, nl);
    text.remove_prefix(nl == std::string_view::npos ? text.size() : nl + 1);
    ++line_no;
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    const auto first = line.find_first_not_of(" \t");
    if (first == std::string_view::npos || line[first] == '#') continue;
    line.remove_prefix(first);
    const auto where = source + ":" + std::to_string(line_no);
    const auto sp = line.find_first_of(" \t");
    if (sp == std::string_view::npos)
      return makeError(ErrorCode::InvalidParams, "bad_tokens_file",
                       where + ": expected \"<role> <token>\" (role operator or viewer)");
    const std::string_view role_text = line.substr(0, sp);
    std::string_view token = line.substr(sp);
    token.remove_prefix(token.find_first_not_of(" \t"));
    while (!token.empty() && (token.back() == ' ' || token.back() == '\t')) token.remove_suffix(1);
    Role role;
    if (role_text == "operator") role = Role::kOperator;
    else if (role_text == "viewer") role = Role::kViewer;
    else
      return makeError(ErrorCode::InvalidParams, "bad_tokens_file",
                       where + ": unknown role \"" + std::string(role_text) + "\" (operator or viewer)");
    // The token itself is never quoted back: the message says what is wrong with it.
    if (token.size() < kMinToken || token.size() > kMaxToken)
      return makeError(ErrorCode::InvalidParams, "bad_tokens_file",
                       where + ": the token must be " + std::to_string(kMinToken) + " to " +
                           std::to_string(kMaxToken) + " characters (it has " + std::to_string(token.size()) + ")");
    for (char c : token)
      if (!isTokenChar(c))
        return makeError(ErrorCode::InvalidParams, "bad_tokens_file",
                         where + ": the token holds a space or a non-printable character");
    t.entries_.push_back({role, std::string(token)});
  }
  if (t.entries_.empty())
    return makeError(ErrorCode::InvalidParams, "bad_tokens_file",
                     source + ": holds no token (lines \"<role> <token>\", role operator or viewer)");
  return t;
}

Result<Tokens> Tokens::load(const std::filesystem::path& file) {
  const std::string name = file.string();
  // O_NOFOLLOW-free on purpose: a symlinked tokens file is fine, its target's mode is what counts.
  const int fd = ::open(name.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0)
    return makeError(ErrorCode::Storage, "io_error", "cannot read the tokens file " + name + ": " + std::strerror(errno));
  struct stat st {};
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    ::close(fd);
    return makeError(ErrorCode::InvalidParams, "bad_tokens_file", "the tokens file " + name + " is not a regular file");
  }
  if ((st.st_mode & 077) != 0) {
    ::close(fd);
    char mode[8];
    std::snprintf(mode, sizeof mode, "%04o", static_cast<unsigned>(st.st_mode & 07777));
    return makeError(ErrorCode::NotAllowed, "tokens_file_mode",
                     "the tokens file " + name + " has mode " + mode +
                         ": other users may read or change it; make it 0600 (chmod 600 " + name + ")");
  }
  if (static_cast<std::size_t>(st.st_size) > kMaxFileBytes) {
    ::close(fd);
    return makeError(ErrorCode::InvalidParams, "bad_tokens_file", "the tokens file " + name + " is over 1 MiB");
  }
  std::string text(static_cast<std::size_t>(st.st_size), '\0');
  std::size_t got = 0;
  while (got < text.size()) {
    const ssize_t n = ::read(fd, text.data() + got, text.size() - got);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) break;
    got += static_cast<std::size_t>(n);
  }
  ::close(fd);
  text.resize(got);
  return parse(text, name);
}

std::optional<Role> Tokens::check(std::string_view token) const {
  // No early exit anywhere: the time depends on the table and the candidate's
  // length, never on how many bytes of any token it got right.
  std::optional<Role> found;
  for (const auto& e : entries_) {
    const std::size_t n = std::max(e.token.size(), token.size());
    unsigned diff = static_cast<unsigned>(e.token.size() ^ token.size());
    for (std::size_t i = 0; i < n; ++i) {
      const auto a = static_cast<unsigned char>(i < e.token.size() ? e.token[i] : 0);
      const auto b = static_cast<unsigned char>(i < token.size() ? token[i] : 0);
      diff |= a ^ b;
    }
    // Branches only on whether this entry matched, after the whole compare.
    const bool match = diff == 0;
    if (match && !found) found = e.role;
  }
  return found;
}

}  // namespace polarig::protocol
