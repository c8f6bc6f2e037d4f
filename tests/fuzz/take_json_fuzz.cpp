// Fuzz target: the two readers of take.json, on any bytes as take.json.
// A storage root holds one session (a valid session.json listing the take)
// and one take directory with 15 small 16-bit frames of one camera, cam0, in
// the names the 15-shot protocol gives them; the input is its take.json. An
// input with a NUL byte (never in JSON text) is take.json before it and the
// session's session.json after it, so recovery's reading of both is fuzzed.
//  1. storage: SessionStore::init() (start-up recovery), then listSessions(),
//     takePath() and sessionManifest(), as the daemon and capture.wait use them.
//  2. reconstruction: reconstructTake() on the take directory.
// Invariants: no exception escapes (both run on daemon threads that catch
// nothing); recovery leaves no take "capturing" when it succeeded; a failed
// reconstruction leaves no temporary directory in recon/ (all or nothing).
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <spdlog/spdlog.h>

#include "fuzz_check.h"
#include "polarig/reconstruction/reconstruct.h"
#include "polarig/storage/frame_writer.h"
#include "polarig/storage/session_store.h"

namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;

constexpr const char* kSubject = "emily";
constexpr const char* kSession = "20261217T073000Z-f00d";
constexpr const char* kTake = "001-neutral";
constexpr int kWidth = 8, kHeight = 6;

// The frame files of the seed take (tests/fuzz/corpus/take_json/*).
const std::vector<std::string> kFrames = {
    "00_dark_cross",  "01_full_cross",     "02_xp_cross",     "03_xm_cross",     "04_yp_cross",
    "05_ym_cross",    "06_zp_cross",       "07_zm_cross",     "08_full_parallel", "09_xp_parallel",
    "10_xm_parallel", "11_yp_parallel",    "12_ym_parallel",  "13_zp_parallel",  "14_zm_parallel"};

// A 16-bit binary PGM (big-endian samples, as the frame writer stores them)
// whose values differ per shot and per pixel, so the maps are not degenerate.
std::string pgm(int shot) {
  std::string out = "P5\n" + std::to_string(kWidth) + " " + std::to_string(kHeight) + "\n4095\n";
  for (int y = 0; y < kHeight; ++y)
    for (int x = 0; x < kWidth; ++x) {
      const int v = shot == 0 ? 64 : 64 + 200 * (1 + shot % 7) + 37 * x + 11 * y + (shot >= 8 ? 300 : 0);
      out.push_back(static_cast<char>(v >> 8));
      out.push_back(static_cast<char>(v & 0xff));
    }
  return out;
}

struct Fixture {
  fs::path root;
  fs::path take_dir;
  std::vector<std::string> frame_bytes;
  std::string session_json;
  polarig::storage::FrameWriter* writer = nullptr;
};

Fixture& fixture() {
  static Fixture* f = [] {
    spdlog::set_level(spdlog::level::off);  // recovery warns about every bad manifest
    auto* fx = new Fixture;
    std::error_code ec;
    const char* parent = fs::is_directory("/dev/shm", ec) ? "/dev/shm" : "/tmp";
    fx->root = polarig::fuzz::processTempDir(parent, "polarig-fuzz-take") / "root";
    fx->take_dir = fx->root / kSubject / kSession / "takes" / kTake;
    for (std::size_t i = 0; i < kFrames.size(); ++i) fx->frame_bytes.push_back(pgm(static_cast<int>(i)));
    fx->session_json = json{{"format", "polarig.session/1"},
                            {"session_id", kSession},
                            {"subject", kSubject},
                            {"operator", ""},
                            {"notes", ""},
                            {"opened_at", "2026-12-17T07:30:00.000Z"},
                            {"closed_at", nullptr},
                            {"closed", false},
                            {"takes", json::array({{{"take_id", kTake},
                                                    {"expression", "neutral"},
                                                    {"status", "capturing"},
                                                    {"path", std::string("takes/") + kTake}}})}}
                           .dump(2);
    polarig::storage::FrameWriter::Options options;
    options.threads = 1;
    options.sync = false;
    fx->writer = new polarig::storage::FrameWriter(options);
    return fx;
  }();
  return *f;
}

void writeFile(const fs::path& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  FUZZ_CHECK(out.good());
}

// A fresh root: the session, the take's frames and the input as take.json.
void layOut(Fixture& fx, const std::string& take_json, const std::string& session_json) {
  std::error_code ec;
  fs::remove_all(fx.root, ec);
  FUZZ_CHECK(!ec);
  const fs::path frames = fx.take_dir / "frames" / "cam0";
  fs::create_directories(frames, ec);
  FUZZ_CHECK(!ec);
  for (std::size_t i = 0; i < kFrames.size(); ++i) writeFile(frames / (kFrames[i] + ".pgm"), fx.frame_bytes[i]);
  writeFile(fx.root / kSubject / kSession / "session.json", session_json);
  writeFile(fx.take_dir / "take.json", take_json);
}

std::string readAll(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  Fixture& fx = fixture();
  const std::string input(reinterpret_cast<const char*>(data), size);
  const std::size_t nul = input.find('\0');
  if (nul == std::string::npos)
    layOut(fx, input, fx.session_json);
  else
    layOut(fx, input.substr(0, nul), input.substr(nul + 1));

  {
    polarig::storage::SessionStore store(fx.root, *fx.writer);
    const polarig::Status init = store.init();
    if (init.ok()) {
      const json after = json::parse(readAll(fx.take_dir / "take.json"), nullptr, false);
      if (after.is_object() && after.contains("status"))
        FUZZ_CHECK(after.at("status") != "capturing");
    }
    (void)store.listSessions(std::nullopt);
    (void)store.listSessions(std::string(kSubject));
    (void)store.takePath(kTake);
    (void)store.sessionManifest(std::string(kSession));
  }

  polarig::reconstruction::ReconOptions options;
  options.threads = 1;
  options.previews = false;
  options.exr_compression = "none";
  const auto outcome = polarig::reconstruction::reconstructTake(fx.take_dir, options);
  if (!outcome.ok()) {
    std::error_code ec;
    for (fs::directory_iterator it(fx.take_dir / "recon", ec), end; !ec && it != end; it.increment(ec))
      FUZZ_CHECK(it->path().filename().string().find(".tmp-") == std::string::npos);
  }
  return 0;
}
