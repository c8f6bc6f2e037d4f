// Helpers shared by the fuzz targets. FUZZ_CHECK aborts on a broken
// invariant, which libFuzzer (and the corpus replay under CTest) reports as a
// crash with the input that caused it. Thread-safety: reentrant.
#pragma once

#include <stdlib.h>
#include <unistd.h>

#include <cstdio>
#include <filesystem>
#include <string>
#include <system_error>

#define FUZZ_CHECK(cond)                                                                   \
  do {                                                                                     \
    if (!(cond)) {                                                                         \
      std::fprintf(stderr, "%s:%d: fuzz invariant broken: %s\n", __FILE__, __LINE__, #cond); \
      std::abort();                                                                        \
    }                                                                                      \
  } while (0)

namespace polarig::fuzz {

// A directory made once per process under `parent` and removed at exit.
// Never destroyed before the exit handler runs (it is leaked on purpose).
inline const std::filesystem::path& processTempDir(const char* parent, const char* prefix) {
  static const std::filesystem::path* dir = [&] {
    std::string tmpl = std::string(parent) + "/" + prefix + ".XXXXXX";
    const char* made = ::mkdtemp(tmpl.data());
    FUZZ_CHECK(made != nullptr);
    auto* d = new std::filesystem::path(made);
    std::atexit([] {
      std::error_code ec;
      std::filesystem::remove_all(*dir, ec);
    });
    return d;
  }();
  return *dir;
}

}  // namespace polarig::fuzz
