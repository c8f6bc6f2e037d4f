// reconstructTake on take directories on disk: the outputs of SESSION_FORMAT.md,
// the atomic replacement, and bad input (error naming the file or shot,
// nothing in recon/), also through `polarig reconstruct` (exit status 2).
#include <gtest/gtest.h>
#include <stdlib.h>
#include <sys/wait.h>

#include <fstream>
#include <iterator>
#include <map>

#include "sphere.h"

namespace polarig::recontest {
namespace {

using reconstruction::ReconOptions;
using reconstruction::reconstructTake;

class TakeDir : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/polarig-recontest.XXXXXX";
    root_ = ::mkdtemp(tmpl);
    take_ = root_ / "001-test";
    cams_ = {lookAtCamera("cam0", 160, 120, 700, 25, 5, 1.0), lookAtCamera("cam1", 160, 120, 700, -25, 5, 1.0)};
    defs_ = protocol15();
    for (const auto& c : cams_) frames_.push_back(render(c, defs_, {}, Scene{}));
    writeTake(take_, cams_, frames_, {}, defs_);
  }
  void TearDown() override { fs::remove_all(root_); }

  json manifest() const {
    std::ifstream in(take_ / "take.json");
    return json::parse(in);
  }
  void setManifest(const json& m) const { std::ofstream(take_ / "take.json") << m.dump(2); }

  // Nothing at all in recon/ (it may not exist).
  bool reconEmpty() const {
    std::error_code ec;
    if (!fs::exists(take_ / "recon", ec)) return true;
    return fs::is_empty(take_ / "recon", ec);
  }

  void expectError(const std::string& needle) {
    auto r = reconstructTake(take_, ReconOptions{});
    ASSERT_FALSE(r.ok());
    EXPECT_NE(r.error().message.find(needle), std::string::npos) << r.error().message;
    EXPECT_EQ(r.error().message.find('\n'), std::string::npos) << "one line";
    EXPECT_TRUE(reconEmpty());
  }

  fs::path root_, take_;
  std::vector<CameraInfo> cams_;
  std::vector<ShotDef> defs_;
  std::vector<std::vector<ShotFrame>> frames_;
};

TEST_F(TakeDir, WritesEveryOutput) {
  auto r = reconstructTake(take_, ReconOptions{});
  ASSERT_TRUE(r.ok()) << r.error().message;
  for (const char* cam : {"cam0", "cam1"}) {
    const fs::path d = take_ / "recon" / cam;
    for (const char* f : {"normal_diffuse.exr", "normal_specular.exr", "albedo_diffuse.exr", "albedo_specular.exr",
                          "mask.png", "normal_diffuse.png", "normal_specular.png", "albedo_diffuse.png",
                          "albedo_specular.png", "contact_sheet.png", "recon.json", "specular_exponent.exr",
                          "specular_exponent.png"})
      EXPECT_TRUE(fs::exists(d / f)) << d / f;
    const cv::Mat n = readExr(d / "normal_diffuse.exr");
    ASSERT_EQ(n.type(), CV_32FC3);
    EXPECT_EQ(n.cols, 160);
    const cv::Mat a = readExr(d / "albedo_diffuse.exr");
    EXPECT_EQ(a.type(), CV_32FC1);
    const cv::Mat m = cv::imread((d / "mask.png").string(), cv::IMREAD_UNCHANGED);
    EXPECT_EQ(m.type(), CV_8UC1);
    std::ifstream in(d / "recon.json");
    const json rj = json::parse(in);
    EXPECT_EQ(rj["format"], "polarig.recon/1");
    EXPECT_EQ(rj["inputs"].size(), 15u);
    EXPECT_TRUE(rj["metrics"].contains("valid_fraction"));
    EXPECT_TRUE(rj["metrics"]["motion"]["score"].is_number());
    // The filter widths were chosen from the data, and say so.
    EXPECT_EQ(rj["parameters"]["normal_filters"]["diffuse"]["method"], "sure") << rj["parameters"].dump();
    EXPECT_TRUE(rj["parameters"]["normal_filters"]["specular"]["estimated_rms_deg"].is_number());
    EXPECT_EQ(rj["parameters"]["exr_compression"], "rle");
    EXPECT_EQ(readExr(d / "specular_exponent.exr").type(), CV_32FC1);
    EXPECT_EQ(r.value().outputs[cam]["dir"], d.string());
  }
  EXPECT_FALSE(r.value().metrics["retake_advised"].get<bool>());
  // The file's R, G, B are x, y, z: the sphere's normal at the centre pixel
  // points back toward cam0 (+x side, +z).
  Truth t;
  render(cams_[0], {{"full", "cross"}}, {}, Scene{}, &t);
  const cv::Mat n = readExr(take_ / "recon/cam0/normal_diffuse.exr");
  const cv::Mat m = cv::imread((take_ / "recon/cam0/mask.png").string(), cv::IMREAD_UNCHANGED);
  EXPECT_LT(angularError(n, t.normal, m, t.mask).mean_deg, 0.5);
  // Again: replaced atomically, no temporary directory left.
  auto again = reconstructTake(take_, ReconOptions{});
  ASSERT_TRUE(again.ok());
  int entries = 0;
  for (const auto& e : fs::directory_iterator(take_ / "recon")) {
    ++entries;
    EXPECT_EQ(e.path().filename().string().find('.'), std::string::npos) << e.path();
  }
  EXPECT_EQ(entries, 2);
}

// Writing the maps while the camera is still computed (the default) gives
// the same files, byte for byte, as writing them after it; only recon.json's
// timing differs.
TEST_F(TakeDir, FilesWrittenDuringTheComputeAreTheSameAsAfterIt) {
  auto readAll = [](const fs::path& p) {
    std::ifstream in(p, std::ios::binary);
    return std::string(std::istreambuf_iterator<char>(in), {});
  };
  std::map<std::string, std::string> during, after;
  for (bool overlap : {true, false}) {
    ReconOptions opt;
    opt.overlap_writes = overlap;
    auto r = reconstructTake(take_, opt);
    ASSERT_TRUE(r.ok()) << r.error().message;
    auto& into = overlap ? during : after;
    for (const auto& cam : {"cam0", "cam1"})
      for (const auto& e : fs::directory_iterator(take_ / "recon" / cam))
        if (e.path().filename() != "recon.json") into[std::string(cam) + "/" + e.path().filename().string()] = readAll(e.path());
  }
  EXPECT_EQ(during.size(), after.size());
  EXPECT_GE(during.size(), 20u);  // 2 cameras x (5 EXR + mask + 5 previews + contact sheet)
  for (const auto& [name, bytes] : during) {
    ASSERT_TRUE(after.count(name)) << name;
    EXPECT_TRUE(bytes == after.at(name)) << name << " differs";
  }
}

TEST_F(TakeDir, OneCamera) {
  ReconOptions o;
  o.camera = "cam1";
  auto r = reconstructTake(take_, o);
  ASSERT_TRUE(r.ok()) << r.error().message;
  EXPECT_TRUE(fs::exists(take_ / "recon/cam1/normal_diffuse.exr"));
  EXPECT_FALSE(fs::exists(take_ / "recon/cam0"));
  o.camera = "cam7";
  auto bad = reconstructTake(take_, o);
  ASSERT_FALSE(bad.ok());
  EXPECT_NE(bad.error().message.find("cam7"), std::string::npos);
}

TEST_F(TakeDir, SupersededShotIsSkipped) {
  json m = manifest();
  json old = m["shots"][3];
  old["superseded"] = true;
  for (auto& f : old["frames"]) f["file"] = "frames/gone.pgm";  // would fail if read
  m["shots"].insert(m["shots"].begin() + 3, old);
  setManifest(m);
  auto r = reconstructTake(take_, ReconOptions{});
  ASSERT_TRUE(r.ok()) << r.error().message;
}

TEST_F(TakeDir, ShotMissing) {
  json m = manifest();
  m["shots"].erase(m["shots"].begin() + 5);
  setManifest(m);
  expectError("shot 5 (y-/cross) is missing");
}

TEST_F(TakeDir, ShotMissingForOneCamera) {
  json m = manifest();
  m["shots"][11]["frames"].erase(1);
  setManifest(m);
  expectError("shot 11 (y+/parallel) is missing for camera cam1");
}

TEST_F(TakeDir, FrameFileMissing) {
  fs::remove(take_ / "frames/cam1/03_xm_cross.pgm");
  expectError("frames/cam1/03_xm_cross.pgm: no such file");
}

TEST_F(TakeDir, SizesDiffer) {
  cv::imwrite((take_ / "frames/cam1/04_yp_cross.pgm").string(), cv::Mat(100, 80, CV_16UC1, cv::Scalar(100)));
  expectError("sizes differ: frames/cam1/04_yp_cross.pgm is 80x100, camera cam1 is 160x120");
}

TEST_F(TakeDir, UnknownPattern) {
  json m = manifest();
  m["shots"][3]["pattern"] = "w+";
  setManifest(m);
  expectError("unknown pattern 'w+' in take.json shots[3]");
}

TEST_F(TakeDir, CorruptImage) {
  // Second camera: cam0's maps are built first and must not survive.
  std::ofstream(take_ / "frames/cam1/07_zm_cross.pgm", std::ios::trunc) << "P5\n160 120\n4095\n\x01\x02garbage";
  expectError("frames/cam1/07_zm_cross.pgm: cannot read image");
}

TEST_F(TakeDir, OlderOutputsStayOnError) {
  ASSERT_TRUE(reconstructTake(take_, ReconOptions{}).ok());
  fs::remove(take_ / "frames/cam0/02_xp_cross.pgm");
  auto r = reconstructTake(take_, ReconOptions{});
  ASSERT_FALSE(r.ok());
  EXPECT_TRUE(fs::exists(take_ / "recon/cam0/normal_diffuse.exr"));
  int entries = 0;
  for ([[maybe_unused]] const auto& e : fs::directory_iterator(take_ / "recon")) ++entries;
  EXPECT_EQ(entries, 2);
}

int runCli(const std::string& args, std::string& out) {
  const std::string cmd = std::string(POLARIG_CLI_BINARY) + " reconstruct " + args + " 2>&1";
  FILE* p = ::popen(cmd.c_str(), "r");
  char buf[4096];
  std::size_t n;
  while ((n = std::fread(buf, 1, sizeof buf, p)) > 0) out.append(buf, n);
  const int st = ::pclose(p);
  return WIFEXITED(st) ? WEXITSTATUS(st) : -1;
}

TEST_F(TakeDir, CliExitCodes) {
  std::string out;
  EXPECT_EQ(runCli(take_.string(), out), 0) << out;
  EXPECT_NE(out.find("cam0: " + (take_ / "recon/cam0").string()), std::string::npos) << out;
  fs::remove_all(take_ / "recon");
  fs::remove(take_ / "frames/cam0/09_xp_parallel.pgm");
  out.clear();
  EXPECT_EQ(runCli(take_.string() + " --camera cam0", out), 2) << out;
  EXPECT_EQ(out, "polarig: reconstruct: frames/cam0/09_xp_parallel.pgm: no such file\n");
  EXPECT_TRUE(reconEmpty());
}

// --per-region-filter reaches recon.json: each map's width per region beside
// the take's; without it there is none.
TEST_F(TakeDir, CliPerRegionFilter) {
  std::string out;
  ASSERT_EQ(runCli(take_.string() + " --camera cam0 --no-geometry --per-region-filter", out), 0) << out;
  auto filters = [&] {
    std::ifstream in(take_ / "recon/cam0/recon.json");
    return json::parse(in)["parameters"]["normal_filters"];
  };
  json f = filters();
  for (const char* m : {"diffuse", "specular"}) {
    ASSERT_TRUE(f[m].contains("regions")) << f.dump();
    const json& g = f[m]["regions"];
    EXPECT_LE(g["min_sigma_px"].get<double>(), g["max_sigma_px"].get<double>());
    EXPECT_GT(g["tiles"].get<int>(), 0);
  }
  out.clear();
  ASSERT_EQ(runCli(take_.string() + " --camera cam0 --no-geometry", out), 0) << out;
  f = filters();
  EXPECT_FALSE(f["specular"].contains("regions")) << f.dump();
}

}  // namespace
}  // namespace polarig::recontest
