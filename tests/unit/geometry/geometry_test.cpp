// Stereo, the Nehab refinement and the geometry outputs on a synthetic
// textured surface seen by two calibrated, distorted cameras (truth known
// exactly; the simulator's face is scored in reconstruction_sim_tests).
#include <gtest/gtest.h>
#include <stdlib.h>

#include <fstream>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "polarig/geometry/geometry.h"
#include "synthetic_rig.h"
#include "synthetic_surface.h"

namespace polarig::geotest {
namespace {

struct Pair {
  CameraModel ref, other;
  SurfaceView vref, vother;
};

const Pair& scene() {
  static const Pair p = [] {
    Pair s;
    s.ref = lookAt("cam0", 480, 400, 1500, {0.10, 0.01, 0.55}, {0, 0, 0.02}, {-0.06, 0.03, 0.0002, -0.0001, 0});
    s.other = lookAt("cam1", 480, 400, 1480, {-0.10, 0.02, 0.55}, {0, 0, 0.02}, {-0.05, 0.02, -0.0002, 0.0002, 0});
    const Surface surf;
    const Texture tex;
    s.vref = renderSurface(s.ref, surf, tex, 0.07);
    s.vother = renderSurface(s.other, surf, tex, 0.07);
    return s;
  }();
  return p;
}

struct DepthScore {
  double rms_mm = 0, coverage = 0, rms_plane_mm = 0;
  std::size_t pixels = 0;
};

// Against truth over the truth mask (eroded: the patch's outline is an
// occlusion edge in one view or the other).
DepthScore score(const cv::Mat& depth, const SurfaceView& truth, int erode_px = 6) {
  cv::Mat m;
  cv::erode(truth.mask, m, cv::Mat(), cv::Point(-1, -1), erode_px);
  DepthScore s;
  double sum = 0;
  std::size_t want = 0;
  std::vector<cv::Vec3d> rows;
  std::vector<double> errs;
  for (int y = 0; y < depth.rows; ++y)
    for (int x = 0; x < depth.cols; ++x) {
      if (!m.at<std::uint8_t>(y, x)) continue;
      ++want;
      const float d = depth.at<float>(y, x);
      if (!(d > 0)) continue;
      const double e = d - truth.depth.at<float>(y, x);
      sum += e * e;
      rows.push_back({static_cast<double>(x), static_cast<double>(y), 1});
      errs.push_back(e);
      ++s.pixels;
    }
  s.rms_mm = 1e3 * std::sqrt(sum / std::max<std::size_t>(1, s.pixels));
  s.coverage = static_cast<double>(s.pixels) / static_cast<double>(std::max<std::size_t>(1, want));
  // After the best-fit plane in (x, y): what a bend or tilt leaves aside.
  cv::Mat A(static_cast<int>(rows.size()), 3, CV_64F), b(static_cast<int>(rows.size()), 1, CV_64F), c;
  for (std::size_t i = 0; i < rows.size(); ++i) {
    for (int k = 0; k < 3; ++k) A.at<double>(static_cast<int>(i), k) = rows[i][k];
    b.at<double>(static_cast<int>(i)) = errs[i];
  }
  if (!rows.empty()) {
    cv::solve(A, b, c, cv::DECOMP_SVD);
    const cv::Mat r = A * c - b;
    s.rms_plane_mm = 1e3 * std::sqrt(r.dot(r) / static_cast<double>(rows.size()));
  }
  return s;
}

double meanAngleDeg(const cv::Mat& a, const cv::Mat& b, const cv::Mat& mask) {
  double sum = 0;
  std::size_t n = 0;
  for (int y = 0; y < a.rows; ++y)
    for (int x = 0; x < a.cols; ++x) {
      if (!mask.at<std::uint8_t>(y, x)) continue;
      const cv::Vec3f u = a.at<cv::Vec3f>(y, x), v = b.at<cv::Vec3f>(y, x);
      if (u == cv::Vec3f(0, 0, 0) || v == cv::Vec3f(0, 0, 0)) continue;
      sum += std::acos(std::clamp(static_cast<double>(u.dot(v)) / (cv::norm(u) * cv::norm(v)), -1.0, 1.0)) * 180 / M_PI;
      ++n;
    }
  return n ? sum / static_cast<double>(n) : 180;
}

// Truth normals with Gaussian noise of `deg` per axis (and a tilt about the
// rig's x axis, a low-frequency bias).
cv::Mat noisyNormals(const SurfaceView& v, double deg, double tilt_deg, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<double> g(0, deg * M_PI / 180);
  const double t = tilt_deg * M_PI / 180;
  cv::Mat out = v.normal.clone();
  for (int y = 0; y < out.rows; ++y)
    for (int x = 0; x < out.cols; ++x) {
      cv::Vec3f& m = out.at<cv::Vec3f>(y, x);
      if (m == cv::Vec3f(0, 0, 0)) continue;
      cv::Vec3d n(m[2], m[1], m[0]);
      // The tilt varies across the image (a bend, not a plane's tilt): a
      // full period over the height.
      const double tt = t * std::sin(2 * M_PI * y / out.rows);
      n = cv::Vec3d(n[0], n[1] * std::cos(tt) - n[2] * std::sin(tt), n[1] * std::sin(tt) + n[2] * std::cos(tt));
      n = cv::normalize(n + cv::Vec3d(g(rng), g(rng), g(rng)));
      m = cv::Vec3f(static_cast<float>(n[2]), static_cast<float>(n[1]), static_cast<float>(n[0]));
    }
  return out;
}

TEST(Stereo, TriangulatesTheSurfaceOnTheReferenceGrid) {
  const Pair& s = scene();
  auto r = geometry::stereoDepth(s.ref, s.other, s.vref.image, s.vother.image, s.vref.mask, {});
  ASSERT_TRUE(r.ok()) << r.error().message;
  const DepthScore d = score(r->depth, s.vref);
  std::printf("stereo: RMS %.3f mm over %zu px, coverage %.1f %% (%s)\n", d.rms_mm, d.pixels, 100 * d.coverage,
              r->info.dump().c_str());
  EXPECT_LT(d.rms_mm, 0.3);
  EXPECT_GT(d.coverage, 0.9);
}

TEST(Stereo, ErrorsNameTheCamera) {
  const Pair& s = scene();
  cv::Mat small;
  cv::resize(s.vother.image, small, cv::Size(240, 200));
  auto r = geometry::stereoDepth(s.ref, s.other, s.vref.image, small, s.vref.mask, {});
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.error().message, "camera cam1: image is 240x200, its calibration is for 480x400");
  // Looking away from each other: nothing matches.
  CameraModel away = lookAt("cam1", 480, 400, 1480, {-0.10, 0.02, 0.55}, {-1.5, 0, 0.4});
  auto n = geometry::stereoDepth(s.ref, away, s.vref.image, s.vother.image, s.vref.mask, {});
  ASSERT_FALSE(n.ok());
  EXPECT_NE(n.error().message.find("do not overlap"), std::string::npos) << n.error().message;
}

TEST(Refine, NormalsFixWhatStereoCannot) {
  const Pair& s = scene();
  auto st = geometry::stereoDepth(s.ref, s.other, s.vref.image, s.vother.image, s.vref.mask, {});
  ASSERT_TRUE(st.ok());
  const cv::Mat normals = noisyNormals(s.vref, 1.0, 0, 3);
  auto r = geometry::refineDepth(s.ref, st->depth, normals, {});
  ASSERT_TRUE(r.ok()) << r.error().message;
  const DepthScore before = score(st->depth, s.vref), after = score(r->depth, s.vref);
  cv::Mat m;
  cv::erode(s.vref.mask, m, cv::Mat(), cv::Point(-1, -1), 6);
  const double e_in = meanAngleDeg(normals, s.vref.normal, m), e_out = meanAngleDeg(r->normal, s.vref.normal, m);
  const double e_stereo = meanAngleDeg(geometry::normalsFromDepth(s.ref, st->depth), s.vref.normal, m);
  std::printf("refine: depth RMS %.3f -> %.3f mm (plane removed %.3f mm); normals: stereo %.2f deg, measured %.2f, "
              "refined %.2f (%s)\n",
              before.rms_mm, after.rms_mm, after.rms_plane_mm, e_stereo, e_in, e_out, r->info.dump().c_str());
  EXPECT_LT(after.rms_mm, 0.1);
  EXPECT_LT(after.rms_mm, before.rms_mm);
  EXPECT_LT(e_out, 1.2 * e_in);
  EXPECT_GT(after.coverage, 0.9);
}

TEST(Refine, NormalCorrectionRemovesTheirLowFrequencyBias) {
  // Normals bent by up to 4 degrees over the image height (a low-frequency
  // bias, as a real normal map has) bend a surface that trusts them; the
  // correction takes that band from the stereo surface instead. Shown where
  // the normals dominate (small lambda), where the bend costs most.
  const Pair& s = scene();
  auto st = geometry::stereoDepth(s.ref, s.other, s.vref.image, s.vother.image, s.vref.mask, {});
  ASSERT_TRUE(st.ok());
  const cv::Mat biased = noisyNormals(s.vref, 1.0, 4.0, 3);
  geometry::RefineOptions on, off;
  on.lambda = off.lambda = 0.002;
  off.normal_lowpass_mm = 0;
  auto with = geometry::refineDepth(s.ref, st->depth, biased, on);
  auto without = geometry::refineDepth(s.ref, st->depth, biased, off);
  ASSERT_TRUE(with.ok() && without.ok());
  const DepthScore a = score(with->depth, s.vref), b = score(without->depth, s.vref);
  std::printf("4 deg normal bend, lambda 0.002: refined RMS %.3f mm with the correction, %.3f mm without\n", a.rms_mm,
              b.rms_mm);
  EXPECT_LT(a.rms_mm, 0.8 * b.rms_mm);
  // At the default lambda the bend stays within the target either way.
  auto def = geometry::refineDepth(s.ref, st->depth, biased, {});
  ASSERT_TRUE(def.ok());
  EXPECT_LT(score(def->depth, s.vref).rms_mm, 0.1);
}

TEST(Mesh, BinaryPlyWithNormalsAndColour) {
  const Pair& s = scene();
  char tmpl[] = "/tmp/polarig-geomesh.XXXXXX";
  const fs::path dir = ::mkdtemp(tmpl);
  cv::Mat depth = s.vref.depth.clone();
  // A step: triangles across it are dropped.
  for (int y = 0; y < depth.rows; ++y)
    for (int x = depth.cols / 2; x < depth.cols; ++x)
      if (depth.at<float>(y, x) > 0) depth.at<float>(y, x) -= 0.02f;
  auto st = geometry::writeMeshPly(dir / "mesh.ply", s.ref, depth, s.vref.normal, s.vref.image, 0.005);
  ASSERT_TRUE(st.ok()) << st.error().message;
  std::ifstream in(dir / "mesh.ply", std::ios::binary);
  std::string line, header;
  while (std::getline(in, line) && line != "end_header") header += line + "\n";
  EXPECT_NE(header.find("format binary_little_endian 1.0"), std::string::npos);
  EXPECT_NE(header.find("element vertex " + std::to_string(st->vertices)), std::string::npos);
  EXPECT_NE(header.find("property uchar red"), std::string::npos);
  EXPECT_NE(header.find("property list uchar int vertex_indices"), std::string::npos);
  const std::size_t valid = static_cast<std::size_t>(cv::countNonZero(s.vref.mask));
  EXPECT_EQ(st->vertices, valid);
  // Every 2x2 block of the patch gives two triangles except along the step (and the outline).
  EXPECT_LT(st->faces, 2 * valid);
  EXPECT_GT(st->faces, 2 * valid * 9 / 10);
  // The first vertex is the first valid pixel's point in the rig frame.
  float v[6];
  in.read(reinterpret_cast<char*>(v), sizeof v);
  const cv::Mat pos = geometry::positionsFromDepth(s.ref, depth);
  cv::Point first(-1, -1);
  for (int y = 0; y < depth.rows && first.x < 0; ++y)
    for (int x = 0; x < depth.cols; ++x)
      if (s.vref.mask.at<std::uint8_t>(y, x)) {
        first = {x, y};
        break;
      }
  const cv::Vec3f p = pos.at<cv::Vec3f>(first);
  EXPECT_FLOAT_EQ(v[0], p[2]);
  EXPECT_FLOAT_EQ(v[1], p[1]);
  EXPECT_FLOAT_EQ(v[2], p[0]);
  EXPECT_NEAR(std::hypot(v[3], v[4], v[5]), 1.0, 1e-4);
  fs::remove_all(dir);
}

// A take whose maps are already in recon/: take.json with the calibrated
// cameras, recon/<camera>/ holding what reconstructTake writes.
class GeometryTake : public ::testing::Test {
 protected:
  void SetUp() override {
    setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0);
    char tmpl[] = "/tmp/polarig-geotake.XXXXXX";
    root_ = ::mkdtemp(tmpl);
    take_ = root_ / "002-neutral";
    const Pair& s = scene();
    json cams = json::array();
    for (const auto& [c, v] : {std::pair{&s.ref, &s.vref}, {&s.other, &s.vother}}) {
      cams.push_back(geometry::cameraToJson(*c));
      const fs::path d = take_ / "recon" / c->id;
      fs::create_directories(d);
      cv::imwrite((d / "albedo_diffuse.exr").string(), v->image);
      cv::imwrite((d / "normal_specular.exr").string(), noisyNormals(*v, 1.0, 0, 8));
      cv::imwrite((d / "mask.png").string(), v->mask);
    }
    manifest_ = {{"format", "polarig.take/1"}, {"take_id", "002-neutral"}, {"cameras", cams},
                 {"calibration", {{"id", "fnv1a64:0123456789abcdef"}, {"file", "/rig/calibration.json"}}}};
    std::ofstream(take_ / "take.json") << manifest_.dump(2);
  }
  void TearDown() override { fs::remove_all(root_); }

  fs::path root_, take_;
  json manifest_;
};

TEST_F(GeometryTake, WritesEveryOutput) {
  auto skip = geometry::geometrySkipReason(take_);
  ASSERT_TRUE(skip.ok());
  EXPECT_FALSE(skip.value()) << *skip.value();
  auto r = geometry::reconstructGeometry(take_, {});
  ASSERT_TRUE(r.ok()) << r.error().message;
  const fs::path dir = take_ / "recon" / "geometry" / "cam0";
  for (const char* f : {"position.exr", "depth_stereo.exr", "depth.exr", "normal.exr", "mask.png", "mesh.ply",
                        "preview.png", "geometry.json"})
    EXPECT_TRUE(fs::exists(dir / f)) << f;
  EXPECT_FALSE(fs::exists(take_ / "recon" / "geometry" / "cam1")) << "one pair, cam0 its reference";
  std::ifstream in(dir / "geometry.json");
  const json g = json::parse(in);
  EXPECT_EQ(g.at("pair"), json({"cam0", "cam1"}));
  EXPECT_EQ(g.at("calibration").at("id"), "fnv1a64:0123456789abcdef");
  EXPECT_GT(g.at("metrics").at("coverage").get<double>(), 0.9);
  EXPECT_TRUE(g.at("timing_ms").contains("refine"));
  // The files hold what the contract says: depth in metres, positions in the rig frame.
  const cv::Mat depth = cv::imread((dir / "depth.exr").string(), cv::IMREAD_UNCHANGED);
  const cv::Mat pos = cv::imread((dir / "position.exr").string(), cv::IMREAD_UNCHANGED);
  const cv::Mat mask = cv::imread((dir / "mask.png").string(), cv::IMREAD_UNCHANGED);
  ASSERT_EQ(depth.type(), CV_32FC1);
  ASSERT_EQ(pos.type(), CV_32FC3);
  EXPECT_LT(score(depth, scene().vref).rms_mm, 0.15);
  const cv::Point c(240, 200);
  ASSERT_TRUE(mask.at<std::uint8_t>(c));
  const cv::Vec3f p = pos.at<cv::Vec3f>(c);  // (z, y, x)
  const Surface surf;
  EXPECT_NEAR(p[0], surf.height(p[2], p[1]), 2e-4) << "the point lies on the surface";
  // Again: the old outputs are replaced whole.
  auto again = geometry::reconstructGeometry(take_, {});
  ASSERT_TRUE(again.ok());
  EXPECT_EQ(std::distance(fs::directory_iterator(take_ / "recon" / "geometry"), fs::directory_iterator()), 1)
      << "no temporary directory left";
}

TEST_F(GeometryTake, BadInputNamesItAndWritesNothing) {
  auto expectError = [&](const std::string& needle) {
    auto r = geometry::reconstructGeometry(take_, {});
    ASSERT_FALSE(r.ok());
    EXPECT_NE(r.error().message.find(needle), std::string::npos) << r.error().message;
    EXPECT_EQ(r.error().message.find('\n'), std::string::npos);
    EXPECT_FALSE(fs::exists(take_ / "recon" / "geometry"));
  };
  // A calibration for another image size than the maps.
  json m = manifest_;
  m["cameras"][1]["width"] = 960;
  std::ofstream(take_ / "take.json") << m.dump(2);
  expectError("camera cam1: image is 480x400, its calibration is for 960x400");
  // No calibration: geometry is skipped, and asking for it is an error.
  m = manifest_;
  m.erase("calibration");  // the cameras still carry distortion: typed numbers are no calibration
  std::ofstream(take_ / "take.json") << m.dump(2);
  auto skip = geometry::geometrySkipReason(take_);
  ASSERT_TRUE(skip.ok());
  ASSERT_TRUE(skip.value());
  EXPECT_NE(skip.value()->find("take.json names no calibration"), std::string::npos) << *skip.value();
  expectError("take.json names no calibration (run polarig calibrate");
  auto uncal = geometry::geometrySkipReason(take_, false);
  ASSERT_TRUE(uncal.ok());
  EXPECT_FALSE(uncal.value());
  // Maps missing.
  std::ofstream(take_ / "take.json") << manifest_.dump(2);
  fs::remove(take_ / "recon" / "cam1" / "albedo_diffuse.exr");
  expectError("recon/cam1/albedo_diffuse.exr: no such file");
}

}  // namespace
}  // namespace polarig::geotest
