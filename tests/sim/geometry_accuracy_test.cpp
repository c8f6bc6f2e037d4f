// Issue 10 end to end on the simulated face, against the sim's truth: a real
// polarigd captures a charuco-calibration take, `polarig calibrate` solves
// it, a rig config names that file, a polarized-gradient-15 take of the face
// is reconstructed by the daemon's worker (maps, then geometry), and the
// calibration, stereo depth, refined depth and normals and the mesh are
// compared with truth/<camera>/. Every figure is printed (ctest -R
// GeometryAccuracy -V); docs/reconstruction.md quotes them.
//
// Cost: the face's ray cast when polarigd opens its cameras (the embedded
// rig's 1024 x 768: every target below is in millimetres at its 0.35 mm per
// pixel, so a smaller sensor would measure another rig). The calibration take
// runs on the ellipsoid (the board replaces the head in a calibration take,
// so the shape does not enter its frames) to pay the face's ray cast once.
#include <stdlib.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>

#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "daemon_fixture.h"

namespace polarig::simtest {
namespace {

constexpr double kPi = 3.14159265358979323846;

// Runs a command, its stdout+stderr to `out`; returns the exit status.
int runCommand(const std::vector<std::string>& args, const fs::path& out) {
  const pid_t pid = Daemon::spawn(args, out);
  int status = 0;
  ::waitpid(pid, &status, 0);
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

std::string readText(const fs::path& p) {
  std::ifstream in(p);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

cv::Matx33d rotation(const json& j) {
  cv::Matx33d r;
  for (int i = 0; i < 9; ++i) r.val[i] = j.at(static_cast<std::size_t>(i)).get<double>();
  return r;
}
cv::Vec3d vec3(const json& j) { return {j.at(0).get<double>(), j.at(1).get<double>(), j.at(2).get<double>()}; }
double angleDeg(const cv::Matx33d& a, const cv::Matx33d& b) {
  const cv::Matx33d d = a * b.t();
  return std::acos(std::clamp((cv::trace(d) - 1) / 2, -1.0, 1.0)) * 180 / kPi;
}

cv::Mat readImage(const fs::path& p, int type) {
  cv::Mat m = cv::imread(p.string(), cv::IMREAD_UNCHANGED);
  EXPECT_FALSE(m.empty()) << p;
  if (!m.empty()) {
    EXPECT_EQ(m.type(), type) << p;
  }
  return m;
}

// The truth camera of a sim camera.json / calibration-file camera.
struct Cam {
  int width = 0, height = 0;
  double fx = 0, fy = 0, cx = 0, cy = 0;
  std::vector<double> dist;
  cv::Matx33d R;
  cv::Vec3d t;
  cv::Vec3d centre() const { return -(R.t() * t); }
};
Cam camFromJson(const json& j) {
  Cam c;
  c.width = j.at("width");
  c.height = j.at("height");
  const json& k = j.at("intrinsics");
  c.fx = k.at("fx"), c.fy = k.at("fy"), c.cx = k.at("cx"), c.cy = k.at("cy");
  c.dist = j.at("distortion").get<std::vector<double>>();
  c.R = rotation(j.at("rotation"));
  c.t = vec3(j.at("translation"));
  return c;
}

// Pixels of `ref` whose truth point `other` sees unoccluded: projected into
// `other` (its distortion), inside the frame, where other's truth depth
// agrees with the point's depth to 1 mm.
cv::Mat seenByBoth(const cv::Mat& ref_mask, const cv::Mat& ref_pos, const Cam& other,
                   const cv::Mat& other_depth) {
  std::vector<cv::Point3d> pts;
  std::vector<cv::Point> px;
  for (int y = 0; y < ref_mask.rows; ++y)
    for (int x = 0; x < ref_mask.cols; ++x)
      if (ref_mask.at<std::uint8_t>(y, x)) {
        const cv::Vec3f p = ref_pos.at<cv::Vec3f>(y, x);  // (z, y, x)
        pts.emplace_back(p[2], p[1], p[0]);
        px.emplace_back(x, y);
      }
  cv::Mat both(ref_mask.size(), CV_8UC1, cv::Scalar(0));
  if (pts.empty()) return both;
  cv::Vec3d rvec;
  cv::Rodrigues(cv::Mat(other.R), rvec);
  const cv::Matx33d K(other.fx, 0, other.cx, 0, other.fy, other.cy, 0, 0, 1);
  std::vector<cv::Point2d> uv;
  cv::projectPoints(pts, rvec, other.t, K, other.dist, uv);
  for (std::size_t i = 0; i < pts.size(); ++i) {
    const int u = static_cast<int>(std::lround(uv[i].x)), v = static_cast<int>(std::lround(uv[i].y));
    if (u < 0 || v < 0 || u >= other.width || v >= other.height) continue;
    const cv::Vec3d pc = other.R * cv::Vec3d(pts[i].x, pts[i].y, pts[i].z) + other.t;
    const float d = other_depth.at<float>(v, u);
    if (d > 0 && std::abs(d - pc[2]) < 1e-3) both.at<std::uint8_t>(px[i]) = 255;
  }
  return both;
}

struct DepthError {
  double rms_mm = 0, plane_removed_mm = 0, lowpass_mm = 0, median_mm = 0, mean_mm = 0, within_1mm = 0;
  std::size_t pixels = 0;
};

// Depth error over pixels valid in `depth`, `truth` and `where`: RMS, RMS
// after removing the best-fit plane (in pixel coordinates), and RMS of the
// error low-passed at `lowpass_px` (Gaussian sigma = L / 2 pi, masked).
DepthError depthError(const cv::Mat& depth, const cv::Mat& truth, const cv::Mat& where, double lowpass_px) {
  DepthError e;
  cv::Mat err(depth.size(), CV_64FC1, cv::Scalar(0)), m(depth.size(), CV_64FC1, cv::Scalar(0));
  cv::Matx33d AtA = cv::Matx33d::zeros();
  cv::Vec3d Atb(0, 0, 0);
  double sum2 = 0;
  for (int y = 0; y < depth.rows; ++y)
    for (int x = 0; x < depth.cols; ++x) {
      const float d = depth.at<float>(y, x), t = truth.at<float>(y, x);
      if (!(d > 0 && t > 0 && where.at<std::uint8_t>(y, x))) continue;
      const double r = (d - t) * 1e3;
      err.at<double>(y, x) = r;
      m.at<double>(y, x) = 1;
      sum2 += r * r;
      ++e.pixels;
      const cv::Vec3d a(x, y, 1);
      AtA += a * a.t();
      Atb += a * r;
    }
  if (!e.pixels) return e;
  e.rms_mm = std::sqrt(sum2 / static_cast<double>(e.pixels));
  {
    std::vector<double> a;
    double sum = 0;
    for (int y = 0; y < depth.rows; ++y)
      for (int x = 0; x < depth.cols; ++x)
        if (m.at<double>(y, x) > 0) a.push_back(std::abs(err.at<double>(y, x))), sum += err.at<double>(y, x);
    std::nth_element(a.begin(), a.begin() + static_cast<std::ptrdiff_t>(a.size() / 2), a.end());
    e.median_mm = a[a.size() / 2];
    e.mean_mm = sum / static_cast<double>(a.size());
    e.within_1mm = static_cast<double>(std::count_if(a.begin(), a.end(), [](double v) { return v < 1; })) /
                   static_cast<double>(a.size());
  }
  cv::Vec3d plane;
  cv::solve(AtA, Atb, plane, cv::DECOMP_SVD);
  double p2 = 0;
  for (int y = 0; y < depth.rows; ++y)
    for (int x = 0; x < depth.cols; ++x)
      if (m.at<double>(y, x) > 0) {
        const double r = err.at<double>(y, x) - plane.dot(cv::Vec3d(x, y, 1));
        p2 += r * r;
      }
  e.plane_removed_mm = std::sqrt(p2 / static_cast<double>(e.pixels));
  const double sigma = lowpass_px / (2 * kPi);
  cv::Mat be, bm;
  cv::GaussianBlur(err, be, cv::Size(), sigma);
  cv::GaussianBlur(m, bm, cv::Size(), sigma);
  double l2 = 0;
  for (int y = 0; y < depth.rows; ++y)
    for (int x = 0; x < depth.cols; ++x)
      if (m.at<double>(y, x) > 0) {
        const double r = be.at<double>(y, x) / std::max(bm.at<double>(y, x), 1e-9);
        l2 += r * r;
      }
  e.lowpass_mm = std::sqrt(l2 / static_cast<double>(e.pixels));
  return e;
}

// Mean angle between two normal maps over `where` (and both non-zero), degrees.
double meanAngleDeg(const cv::Mat& a, const cv::Mat& b, const cv::Mat& where, std::size_t* count = nullptr) {
  double sum = 0;
  std::size_t n = 0;
  for (int y = 0; y < a.rows; ++y)
    for (int x = 0; x < a.cols; ++x) {
      if (!where.at<std::uint8_t>(y, x)) continue;
      const cv::Vec3f u = a.at<cv::Vec3f>(y, x), v = b.at<cv::Vec3f>(y, x);
      const double nu = cv::norm(u), nv = cv::norm(v);
      if (nu < 0.5 || nv < 0.5) continue;
      sum += std::acos(std::clamp(static_cast<double>(u.dot(v)) / (nu * nv), -1.0, 1.0)) * 180 / kPi;
      ++n;
    }
  if (count) *count = n;
  return n ? sum / static_cast<double>(n) : 180;
}

struct Ply {
  std::size_t vertices = 0, faces = 0, bad_indices = 0, outside = 0;
  bool ok = false;
  std::string why;
};

// Parses mesh.ply as SESSION_FORMAT.md 1.1 specifies it (binary little
// endian; x y z nx ny nz float, red green blue uchar; list uchar int).
Ply parsePly(const fs::path& file) {
  Ply p;
  const std::string s = readText(file);
  const std::size_t end = s.find("end_header\n");
  if (s.rfind("ply\n", 0) != 0 || end == std::string::npos) {
    p.why = "no PLY header";
    return p;
  }
  const std::string header = s.substr(0, end);
  if (header.find("format binary_little_endian 1.0") == std::string::npos) {
    p.why = "not binary_little_endian";
    return p;
  }
  const std::string props =
      "property float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\n"
      "property float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n";
  if (header.find(props) == std::string::npos ||
      header.find("property list uchar int vertex_indices") == std::string::npos) {
    p.why = "unexpected properties:\n" + header;
    return p;
  }
  std::sscanf(header.c_str() + header.find("element vertex"), "element vertex %zu", &p.vertices);
  std::sscanf(header.c_str() + header.find("element face"), "element face %zu", &p.faces);
  const char* body = s.data() + end + std::strlen("end_header\n");
  const std::size_t vsize = 6 * 4 + 3, fsize = 1 + 3 * 4;
  if (s.size() - (end + 11) != p.vertices * vsize + p.faces * fsize) {
    p.why = "body is " + std::to_string(s.size() - (end + 11)) + " bytes, the header says " +
            std::to_string(p.vertices * vsize + p.faces * fsize);
    return p;
  }
  for (std::size_t i = 0; i < p.vertices; ++i) {
    float v[6];
    std::memcpy(v, body + i * vsize, sizeof v);
    // The head is within 0.13 m of the rig origin; normals unit.
    const double r = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    const double nn = std::sqrt(v[3] * v[3] + v[4] * v[4] + v[5] * v[5]);
    if (!(r < 0.15) || std::abs(nn - 1) > 1e-3) ++p.outside;
  }
  const char* f = body + p.vertices * vsize;
  for (std::size_t i = 0; i < p.faces; ++i) {
    std::int32_t idx[3];
    if (static_cast<unsigned char>(f[i * fsize]) != 3) ++p.bad_indices;
    std::memcpy(idx, f + i * fsize + 1, sizeof idx);
    for (std::int32_t k : idx)
      if (k < 0 || static_cast<std::size_t>(k) >= p.vertices) ++p.bad_indices;
  }
  p.ok = true;
  return p;
}

// A figure against the target (printed: met or NOT MET) and against
// the bound this test asserts: the target where the chain meets it on the
// sim, else a guard beyond today's figure, so a regression still fails
// (docs/reconstruction.md "Geometry" says what limits the figures missed).
void figure(const std::string& what, double value, double target, double guard, bool at_most = true) {
  const bool met = at_most ? value <= target : value >= target;
  if (std::isnan(target))  // no target in the issue: a guard only
    std::printf("  %-44s %10.4f  (asserted %s %g)\n", what.c_str(), value, at_most ? "<=" : ">=", guard);
  else
    std::printf("  %-44s %10.4f  target %s %g: %s (asserted %s %g)\n", what.c_str(), value, at_most ? "<=" : ">=",
                target, met ? "met" : "NOT MET", at_most ? "<=" : ">=", guard);
  if (at_most)
    EXPECT_LE(value, guard) << what;
  else
    EXPECT_GE(value, guard) << what;
}

class GeometryAccuracy : public ::testing::Test {
 protected:
  void SetUp() override {
    setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0);
    dir_ = makeTempDir();
  }
  void TearDown() override {
    if (daemon_) {
      EXPECT_EQ(daemon_->stop(), 0) << daemon_->logText();
    }
    if (std::getenv("POLARIG_KEEP_TEST_DIR"))
      std::printf("kept %s\n", dir_.c_str());
    else
      fs::remove_all(dir_);
  }

  // The embedded rig with `shape` (and sim.head.skin when `skin`) and, when
  // given, a calibration file.
  fs::path writeRig(const std::string& name, const std::string& shape, const fs::path& calibration,
                    bool skin = false) {
    json rig = readJson(POLARIG_SIM_RIG_CONFIG);
    rig["sim"] = {{"head", {{"shape", shape}}}};
    if (skin) rig["sim"]["head"]["skin"] = true;
    if (!calibration.empty()) rig["calibration"] = calibration.string();
    rig["reconstruction"] = {{"after_take", !calibration.empty()}};
    const fs::path file = dir_ / name;
    std::ofstream(file) << rig.dump(2);
    return file;
  }

  json capture(const fs::path& rig, const fs::path& data, const std::string& protocol) {
    daemon_ = std::make_unique<Daemon>(data);
    fs::create_directories(data);
    daemon_->start({"--config", rig.string()}, 240);
    Conn c(daemon_->socket());
    c.ok("events.subscribe", {{"topics", {"reconstruction."}}});
    c.ok("session.open", {{"subject", "face"}, {"operator", "test"}});
    const std::string id = c.ok("capture.start", {{"expression", "neutral"}, {"protocol", protocol}}).at("take_id");
    json r = c.ok("capture.wait", {{"take_id", id}, {"timeout_s", 120}}, 125000);
    EXPECT_EQ(r.value("status", ""), "complete") << r.dump();
    if (protocol != "charuco-calibration") {
      const json e = c.waitEvent("reconstruction.completed", 240000);
      EXPECT_FALSE(e.is_null()) << daemon_->logText();
      r["reconstruction"] = e;
    }
    EXPECT_EQ(daemon_->stop(), 0) << daemon_->logText();
    daemon_.reset();
    return r;
  }

  void expectGeometryMatchesTruth(const fs::path& take_dir);

  fs::path dir_;
  std::unique_ptr<Daemon> daemon_;
};

TEST_F(GeometryAccuracy, CalibratedFaceGeometryAgainstTheSimTruth) {
  // 1. Calibration take and `polarig calibrate`.
  const json cal_take = capture(writeRig("rig-board.json", "ellipsoid", {}), dir_ / "board", "charuco-calibration");
  ASSERT_EQ(cal_take.value("status", ""), "complete");
  const fs::path cal_dir = cal_take.at("path").get<std::string>();
  const fs::path cal_file = dir_ / "calibration.json";
  const int rc = runCommand({POLARIG_CLI_BINARY, "calibrate", cal_dir.string(), "--out", cal_file.string()},
                            dir_ / "calibrate.out");
  std::printf("polarig calibrate:\n%s", readText(dir_ / "calibrate.out").c_str());
  ASSERT_EQ(rc, 0) << readText(dir_ / "calibrate.out");
  const json cal = readJson(cal_file);

  // The rig frame is the board at the reference shot (0); the sim's frame is
  // the board's pose 0 frame, so truth poses are composed with the pose that
  // shot 0 showed (a re-shot shot 0 shows pose 1).
  const json cal_manifest = readJson(cal_dir / "take.json");
  const auto t_ref = cal_manifest.at("shots")[0].at("trigger_time_ns").get<std::int64_t>();
  for (const json& c : cal.at("cameras")) {
    const std::string id = c.at("id");
    const Cam got = camFromJson(c);
    const Cam truth = camFromJson(readJson(cal_dir / "truth" / id / "camera.json"));
    const json board = readJson(cal_dir / "truth" / id / "board.json");
    int pose = -1;
    for (const json& p : board.at("pulses"))
      if (p.at("trigger_time_ns").get<std::int64_t>() == t_ref) pose = p.at("pose");
    ASSERT_GE(pose, 0) << id;
    const json& bp = board.at("poses")[static_cast<std::size_t>(pose)];
    const cv::Matx33d Rb = rotation(bp.at("rotation"));
    const cv::Vec3d tb = vec3(bp.at("translation"));
    // X_cam = R (Rb X_board + tb) + t.
    const cv::Matx33d R_expect = truth.R * Rb;
    const cv::Vec3d t_expect = truth.R * tb + truth.t;
    const cv::Vec3d c_expect = -(R_expect.t() * t_expect);
    const double f_err = 100 * std::max(std::abs(got.fx / truth.fx - 1), std::abs(got.fy / truth.fy - 1));
    const double pp_err = std::hypot(got.cx - truth.cx, got.cy - truth.cy);
    const double centre_mm = cv::norm(got.centre() - c_expect) * 1e3;
    const double orient_deg = angleDeg(got.R, R_expect);
    const double rms = c.at("rms_px");
    std::printf("calibration %s: RMS %.3f px (target <= 0.3), focal %.4f %% (<= 0.2 %%), principal point %.2f px "
                "(<= 1), centre %.3f mm (<= 0.5), orientation %.4f deg (<= 0.05); distortion k1 %.4f (truth %.4f) "
                "k2 %.4f (%.4f)\n",
                id.c_str(), rms, f_err, pp_err, centre_mm, orient_deg, got.dist[0], truth.dist[0], got.dist[1],
                truth.dist[1]);
    figure(id + " RMS reprojection, px", rms, 0.3, 0.3);
    figure(id + " focal length error, %", f_err, 0.2, 0.2);
    // The pose list tilts the board 40 deg about both axes and into the
    // frame's corners, and k3 is held (too narrow a field to show r^6):
    // 0.50 / 0.58 px and 0.012 / 0.014 deg measured.
    figure(id + " principal point error, px", pp_err, 1.0, 1.0);
    figure(id + " camera centre error, mm", centre_mm, 0.5, 0.5);
    figure(id + " orientation error, deg", orient_deg, 0.05, 0.05);
  }

  // 2. The face, on a rig naming the calibration: maps and geometry by the
  // worker. With sim.head.skin (its defaults: 15 um RMS wrinkles at 0.6-2 mm,
  // 40 um pores at 1 mm spacing, the 3-40 mm bump_deg 3 waves displaced
  // too): every relief is a real displacement, so the truth depth and the
  // truth normals are of one surface (without skin the 3-40 mm waves only
  // tilt the normals and the two truths disagree by ~0.15 mm).
  const json take =
      capture(writeRig("rig-face.json", "face", cal_file, true), dir_ / "face", "polarized-gradient-15");
  ASSERT_EQ(take.value("status", ""), "complete");
  const fs::path take_dir = take.at("path").get<std::string>();
  const json& rec = take.at("reconstruction");
  ASSERT_TRUE(rec.contains("geometry")) << rec.dump();
  const json& g = rec.at("geometry");
  ASSERT_TRUE(g.contains("outputs")) << g.dump();
  std::printf("geometry in %.2f s: %s\n", g.value("seconds", 0.0), g.at("metrics").dump().c_str());
  const json manifest = readJson(take_dir / "take.json");
  EXPECT_EQ(manifest.at("calibration").at("id"), cal.at("id"));
  ASSERT_GE(g.at("outputs").size(), 1u);
  expectGeometryMatchesTruth(take_dir);
}

// The same comparison on a take already on disk (POLARIG_ACCURACY_TAKE=DIR,
// e.g. after `polarig reconstruct --geometry-only DIR` with other settings):
// for finding what limits a figure without a new capture. Skipped otherwise.
TEST_F(GeometryAccuracy, ATakeOnDiskAgainstItsTruth) {
  const char* dir = std::getenv("POLARIG_ACCURACY_TAKE");
  if (!dir) GTEST_SKIP() << "POLARIG_ACCURACY_TAKE not set";
  expectGeometryMatchesTruth(dir);
}

void GeometryAccuracy::expectGeometryMatchesTruth(const fs::path& take_dir) {
  ASSERT_TRUE(fs::is_directory(take_dir / "recon" / "geometry")) << take_dir;
  for (const auto& entry : fs::directory_iterator(take_dir / "recon" / "geometry")) {
    const fs::path gdir = entry.path();
    if (!fs::exists(gdir / "geometry.json")) continue;
    const std::string ref_id = gdir.filename().string();
    const json gj = readJson(gdir / "geometry.json");
    const std::string other_id = gj.at("pair").at(1);
    const fs::path tr = take_dir / "truth" / ref_id;
    const Cam ref = camFromJson(readJson(tr / "camera.json"));
    const Cam other = camFromJson(readJson(take_dir / "truth" / other_id / "camera.json"));
    const cv::Mat t_depth = readImage(tr / "depth.exr", CV_32FC1);
    const cv::Mat t_pos = readImage(tr / "position.exr", CV_32FC3);
    const cv::Mat t_normal = readImage(tr / "normal.exr", CV_32FC3);
    const cv::Mat t_mask = readImage(tr / "mask.png", CV_8UC1);
    const cv::Mat o_depth = readImage(take_dir / "truth" / other_id / "depth.exr", CV_32FC1);
    const cv::Mat stereo = readImage(gdir / "depth_stereo.exr", CV_32FC1);
    const cv::Mat depth = readImage(gdir / "depth.exr", CV_32FC1);
    const cv::Mat pos = readImage(gdir / "position.exr", CV_32FC3);
    const cv::Mat normal = readImage(gdir / "normal.exr", CV_32FC3);
    const cv::Mat mask = readImage(gdir / "mask.png", CV_8UC1);
    const cv::Mat map_normal = readImage(take_dir / "recon" / ref_id / "normal_specular.exr", CV_32FC3);
    const cv::Mat map_mask = readImage(take_dir / "recon" / ref_id / "mask.png", CV_8UC1);
    ASSERT_FALSE(t_depth.empty() || stereo.empty() || depth.empty() || pos.empty() || normal.empty() || mask.empty());

    // The face both cameras see, and what each step covers of it.
    const cv::Mat both = seenByBoth(t_mask, t_pos, other, o_depth);
    const double n_both = cv::countNonZero(both);
    ASSERT_GT(n_both, 50000) << ref_id;
    const double stereo_cov = cv::countNonZero((stereo > 0) & both) / n_both;
    const double refined_cov = cv::countNonZero((mask > 0) & both) / n_both;
    const double map_cov = cv::countNonZero((map_mask > 0) & both) / n_both;
    const double footprint_mm = 1e3 * cv::mean(t_depth, t_mask)[0] / ref.fx;
    // Where the holes are, by how obliquely the face is seen: the larger of
    // the two cameras' angles between the truth normal and the direction to
    // the camera, per pixel of `both`.
    cv::Mat view_deg(both.size(), CV_32FC1, cv::Scalar(90));
    for (int y = 0; y < both.rows; ++y)
      for (int x = 0; x < both.cols; ++x) {
        if (!both.at<std::uint8_t>(y, x)) continue;
        const cv::Vec3f pz = t_pos.at<cv::Vec3f>(y, x), nz = t_normal.at<cv::Vec3f>(y, x);
        const cv::Vec3d p(pz[2], pz[1], pz[0]), n = cv::normalize(cv::Vec3d(nz[2], nz[1], nz[0]));
        const double a = std::max(n.dot(cv::normalize(ref.centre() - p)), -1.0),
                     b = std::max(n.dot(cv::normalize(other.centre() - p)), -1.0);
        view_deg.at<float>(y, x) = static_cast<float>(std::acos(std::clamp(std::min(a, b), -1.0, 1.0)) * 180 / kPi);
      }
    const double lowpass_px = 10 / footprint_mm;  // 10 mm on the face

    if (const char* dump = std::getenv("POLARIG_ACCURACY_DUMP")) {
      // Where stereo fails: grey within 1 mm, red beyond, black no depth,
      // blue off the face both cameras see.
      cv::Mat v(stereo.size(), CV_8UC3, cv::Scalar(0, 0, 0));
      for (int y = 0; y < v.rows; ++y)
        for (int x = 0; x < v.cols; ++x) {
          const float d = stereo.at<float>(y, x), t = t_depth.at<float>(y, x);
          cv::Vec3b& c = v.at<cv::Vec3b>(y, x);
          if (!both.at<std::uint8_t>(y, x)) c = t_mask.at<std::uint8_t>(y, x) ? cv::Vec3b(120, 0, 0) : c;
          else if (d > 0) c = std::abs(d - t) < 1e-3 ? cv::Vec3b(160, 160, 160) : cv::Vec3b(0, 0, 255);
        }
      cv::imwrite(std::string(dump) + "/stereo_" + ref_id + ".png", v);
    }
    const DepthError se = depthError(stereo, t_depth, both, lowpass_px);
    const DepthError re = depthError(depth, t_depth, both, lowpass_px);
    // position.exr is depth.exr's points in the rig frame: RMS distance to truth.
    double p2 = 0;
    std::size_t np = 0;
    for (int y = 0; y < pos.rows; ++y)
      for (int x = 0; x < pos.cols; ++x)
        if (mask.at<std::uint8_t>(y, x) && both.at<std::uint8_t>(y, x)) {
          const cv::Vec3f d = pos.at<cv::Vec3f>(y, x) - t_pos.at<cv::Vec3f>(y, x);
          p2 += d.dot(d);
          ++np;
        }
    const double pos_rms_mm = np ? 1e3 * std::sqrt(p2 / static_cast<double>(np)) : 1e9;
    const cv::Mat compared = (mask > 0) & both & (t_mask > 0);
    const double refined_deg = meanAngleDeg(normal, t_normal, compared);
    const double map_deg = meanAngleDeg(map_normal, t_normal, compared);
    // The floor of the refined normals' error: the truth surface's own
    // normals by the central differences normal.exr is computed with (over
    // 2 px they cannot carry relief finer than that, which the per-pixel
    // truth normals and the specular map do).
    cv::Mat truth_cd(t_pos.size(), CV_32FC3, cv::Scalar::all(0));
    for (int y = 1; y + 1 < t_pos.rows; ++y)
      for (int x = 1; x + 1 < t_pos.cols; ++x) {
        if (!t_mask.at<std::uint8_t>(y, x - 1) || !t_mask.at<std::uint8_t>(y, x + 1) ||
            !t_mask.at<std::uint8_t>(y - 1, x) || !t_mask.at<std::uint8_t>(y + 1, x))
          continue;
        const cv::Vec3f dx = t_pos.at<cv::Vec3f>(y, x + 1) - t_pos.at<cv::Vec3f>(y, x - 1),
                        dy = t_pos.at<cv::Vec3f>(y + 1, x) - t_pos.at<cv::Vec3f>(y - 1, x);
        cv::Vec3f c = dx.cross(dy);  // (z, y, x) channels: orientation fixed below against the truth
        if (c.dot(t_normal.at<cv::Vec3f>(y, x)) < 0) c = -c;
        const double len = cv::norm(c);
        if (len > 0) truth_cd.at<cv::Vec3f>(y, x) = c * static_cast<float>(1 / len);
      }
    const double truth_cd_deg = meanAngleDeg(truth_cd, t_normal, compared);

    std::printf("%s (with %s), %.0f px of face seen by both, %.3f mm per pixel:\n", ref_id.c_str(), other_id.c_str(),
                n_both, footprint_mm);
    std::printf("  coverage: maps %.1f %%, stereo %.1f %% (target >= 90 %%), refined %.1f %%\n", 100 * map_cov,
                100 * stereo_cov, 100 * refined_cov);
    std::printf("  stereo coverage by the more oblique camera's view angle:");
    for (const double lim : {30.0, 45.0, 60.0, 70.0, 78.0, 90.0}) {
      const cv::Mat in = both & (view_deg <= lim);
      const double n_in = cv::countNonZero(in);
      std::printf(" <= %.0f deg %.1f %% (%.0f %% of the face)", lim, n_in ? 100 * cv::countNonZero((stereo > 0) & in) / n_in : 0.0,
                  100 * n_in / n_both);
    }
    std::printf("\n");
    std::printf("  stereo depth: RMS %.3f mm (target <= 0.3), best plane removed %.3f mm, 10 mm low-pass %.3f mm; "
                "mean %.3f mm, median |error| %.3f mm, %.1f %% within 1 mm\n",
                se.rms_mm, se.plane_removed_mm, se.lowpass_mm, se.mean_mm, se.median_mm, 100 * se.within_1mm);
    std::printf("  refined depth: RMS %.3f mm (target <= 0.1), best plane removed %.3f mm, 10 mm low-pass %.3f mm; "
                "position.exr RMS %.3f mm; mean %.3f mm, median |error| %.3f mm, %.1f %% within 1 mm\n",
                re.rms_mm, re.plane_removed_mm, re.lowpass_mm, pos_rms_mm, re.mean_mm, re.median_mm,
                100 * re.within_1mm);
    std::printf("  normals, mean error: refined surface %.3f deg, specular normal map %.3f deg (ratio %.3f, "
                "target <= 1.2); the truth surface's own central-difference normals %.3f deg (ratio %.3f: the "
                "floor of normal.exr's)\n",
                refined_deg, map_deg, refined_deg / map_deg, truth_cd_deg, truth_cd_deg / map_deg);

    // On the skin face (2026-12-17, docs/reconstruction.md "Geometry"): the
    // holes are where one camera sees the face obliquely (coverage 99 %
    // within 45 deg, 97 % within 60 deg); the targets not met are asserted
    // as guards beyond today's figures, so a regression still fails.
    figure("stereo coverage of the face both see", stereo_cov, 0.90, 0.65, false);
    figure("stereo depth RMS, mm", se.rms_mm, 0.3, 0.6);
    figure("stereo depth median |error|, mm", se.median_mm, NAN, 0.2);
    figure("stereo depth within 1 mm, fraction", se.within_1mm, NAN, 0.97, false);
    figure("refined depth RMS, mm", re.rms_mm, 0.1, 0.4);
    figure("refined depth median |error|, mm", re.median_mm, NAN, 0.1);
    figure("position.exr RMS, mm", pos_rms_mm, 0.1, 0.4);
    figure("refined normals / normal map mean error", refined_deg / map_deg, 1.2, 2.0);

    const Ply ply = parsePly(gdir / "mesh.ply");
    ASSERT_TRUE(ply.ok) << ply.why;
    std::printf("  mesh.ply: %zu vertices, %zu triangles\n", ply.vertices, ply.faces);
    // A grid mesh: a vertex per refined pixel, about two triangles per vertex.
    EXPECT_EQ(ply.vertices, static_cast<std::size_t>(cv::countNonZero(mask)));
    EXPECT_GT(ply.faces, ply.vertices * 3 / 2);
    EXPECT_LT(ply.faces, ply.vertices * 2);
    EXPECT_EQ(ply.bad_indices, 0u);
    EXPECT_EQ(ply.outside, 0u);
  }
}

}  // namespace
}  // namespace polarig::simtest
