// Links the installed reconstruction core and calls it: a directory without
// take.json must be refused by name (NotFound), and a take directory given on
// the command line is reconstructed.
#include <cstdio>
#include <filesystem>

#include "polarig/reconstruction/reconstruct.h"

int main(int argc, char** argv) {
  namespace fs = std::filesystem;
  const fs::path empty = fs::temp_directory_path() / "polarig-consumer-empty";
  fs::create_directories(empty);
  auto r = polarig::reconstruction::reconstructTake(empty, {});
  fs::remove_all(empty);
  if (r || r.error().message.find("take.json") == std::string::npos) {
    std::fprintf(stderr, "recon_consumer: an empty directory was not refused for its missing take.json\n");
    return 1;
  }
  std::printf("recon_consumer: refused: %s\n", r.error().message.c_str());
  if (argc > 1) {
    polarig::reconstruction::ReconOptions o;
    o.previews = false;
    auto done = polarig::reconstruction::reconstructTake(argv[1], o);
    if (!done) {
      std::fprintf(stderr, "recon_consumer: %s\n", done.error().message.c_str());
      return 1;
    }
    std::printf("recon_consumer: %s in %.2f s\n", done->outputs.dump().c_str(), done->seconds);
  }
  return 0;
}
