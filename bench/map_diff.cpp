// map_diff A B [--tol T]: every map (*.exr, *.png) under A's recon/
// directories against the same path under B: identical bytes, or equal
// within T (default 1e-6, absolute, per channel; NaN where the other has
// NaN). bench/slurm_vs_local.sh uses it to say whether two runs made the same
// maps. Prints one line per file that is not byte-identical and a summary;
// exits 1 if a file is missing in B or differs by more than T.
#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <iterator>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

namespace fs = std::filesystem;

namespace {

std::string bytesOf(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), {}};
}

// Largest |a - b| over every channel; -1 if the images cannot be compared
// (unreadable, other size, type or NaN pattern).
double maxDifference(const fs::path& a, const fs::path& b, std::string& why) {
  cv::Mat ma = cv::imread(a.string(), cv::IMREAD_UNCHANGED), mb = cv::imread(b.string(), cv::IMREAD_UNCHANGED);
  if (ma.empty() || mb.empty()) return why = "unreadable", -1;
  if (ma.size() != mb.size() || ma.type() != mb.type()) return why = "other size or type", -1;
  cv::Mat fa, fb;
  ma.convertTo(fa, CV_64F);
  mb.convertTo(fb, CV_64F);
  fa = fa.reshape(1);
  fb = fb.reshape(1);
  double worst = 0;
  for (int y = 0; y < fa.rows; ++y) {
    const double* pa = fa.ptr<double>(y);
    const double* pb = fb.ptr<double>(y);
    for (int x = 0; x < fa.cols; ++x) {
      const bool na = std::isnan(pa[x]), nb = std::isnan(pb[x]);
      if (na != nb) return why = "NaN in one only", -1;
      if (!na) worst = std::max(worst, std::abs(pa[x] - pb[x]));
    }
  }
  return worst;
}

}  // namespace

int main(int argc, char** argv) {
  setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0);  // before OpenCV reads its first EXR
  CLI::App app{"compare the maps of two copies of the same takes"};
  std::string dir_a, dir_b;
  double tol = 1e-6;
  app.add_option("A", dir_a, "a storage root, session or take directory")->required();
  app.add_option("B", dir_b, "the same under another root")->required();
  app.add_option("--tol", tol, "largest absolute difference that counts as equal")->capture_default_str();
  CLI11_PARSE(app, argc, argv);

  std::vector<fs::path> files;
  for (const auto& e : fs::recursive_directory_iterator(dir_a)) {
    const fs::path rel = fs::relative(e.path(), dir_a);
    const std::string ext = e.path().extension().string();
    bool in_recon = false;
    for (const auto& part : rel) in_recon = in_recon || part == "recon";
    if (e.is_regular_file() && in_recon && (ext == ".exr" || ext == ".png")) files.push_back(rel);
  }
  std::sort(files.begin(), files.end());
  std::size_t identical = 0, within = 0, over = 0, missing = 0;
  double worst = 0;
  for (const auto& rel : files) {
    const fs::path a = fs::path(dir_a) / rel, b = fs::path(dir_b) / rel;
    if (!fs::exists(b)) {
      ++missing;
      std::cout << "missing in B: " << rel.string() << "\n";
      continue;
    }
    if (bytesOf(a) == bytesOf(b)) {
      ++identical;
      continue;
    }
    std::string why;
    const double d = maxDifference(a, b, why);
    if (d < 0 || d > tol) {
      ++over;
      std::cout << "differs: " << rel.string() << ": " << (d < 0 ? why : "max |difference| " + std::to_string(d))
                << "\n";
    } else {
      ++within;
      std::cout << "within " << tol << ": " << rel.string() << ": max |difference| " << d << "\n";
    }
    if (d > worst) worst = d;
  }
  std::cout << "maps compared: " << files.size() << "; byte-identical " << identical << ", within " << tol << " "
            << within << ", differ " << over << ", missing " << missing << "; max |difference| " << worst << "\n";
  return over + missing > 0 || files.empty() ? 1 : 0;
}
