// The normal filter's Gaussian (reconstruction/src/gaussian.h): the
// half-resolution path for wide widths against a direct Gaussian.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <random>

#include <opencv2/imgproc.hpp>

#include "../../../reconstruction/src/adaptive_filter.h"
#include "../../../reconstruction/src/gaussian.h"

using namespace polarig::reconstruction::detail;

namespace {

// The sampled Gaussian, normalised, cut at 5 sigma: the filter it approximates.
cv::Mat directGaussian(const cv::Mat& src, double sigma) {
  const int r = static_cast<int>(std::ceil(5 * sigma));
  cv::Mat out;
  cv::GaussianBlur(src, out, cv::Size(2 * r + 1, 2 * r + 1), sigma, sigma, cv::BORDER_REPLICATE);
  return out;
}

}  // namespace

// The impulse response at an even and an odd position (the interpolation is
// not shift invariant): largest error against the direct Gaussian's peak, and
// the fraction of the response's mass misplaced (half the L1 difference).
TEST(Gaussian, WideImpulseResponseMatchesDirectGaussian) {
  for (double sigma : {kWideSigmaPx, 4.0, 6.0}) {
    for (int at : {80, 81}) {
      cv::Mat impulse(161, 161, CV_32FC1, cv::Scalar(0));
      impulse.at<float>(at, at) = 1;
      cv::Mat fast;
      gaussianFilter(impulse, fast, sigma, 2);
      const cv::Mat exact = directGaussian(impulse, sigma);
      double peak = 0, worst = 0;
      cv::minMaxLoc(exact, nullptr, &peak);
      cv::minMaxLoc(cv::abs(fast - exact), nullptr, &worst);
      const double misplaced = cv::norm(fast, exact, cv::NORM_L1) / 2;
      std::printf("sigma %.1f, impulse at %d: max error %.2f %% of the peak, %.2f %% of the mass misplaced, sum %.6f\n",
                  sigma, at, 100 * worst / peak, 100 * misplaced, cv::sum(fast)[0]);
      // Measured 2026-12-17: 1.30 % / 0.35 % at 3 px, 0.33 % / 0.14 % at 4, 0.25 % / 0.21 % at 6.
      EXPECT_LT(worst / peak, 0.015) << sigma << " " << at;
      EXPECT_LT(misplaced, 0.005) << sigma << " " << at;
      EXPECT_NEAR(cv::sum(fast)[0], 1.0, 1e-4);
    }
  }
}

// What the normal filter keeps is the direction: on a noisy field of
// vectors (smoothly varying direction, 10 degrees of noise per pixel, lengths
// that vary like an albedo, zero outside a disc as outside the mask) the
// direction of the half-resolution path against the direct Gaussian the
// narrow path and the width choice use (cut at 2.5 sigma), beside the
// filtered field's own error against the noise-free direction.
TEST(Gaussian, WideFilterKeepsTheDirectionsOfADirectGaussian) {
  const int w = 400, h = 300;
  cv::Mat field(h, w, CV_32FC3, cv::Scalar::all(0)), truth(h, w, CV_32FC3, cv::Scalar::all(0));
  std::mt19937 rng(7);
  std::normal_distribution<float> noise(0, static_cast<float>(10 * M_PI / 180));
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      const double dx = (x - w / 2.0) / 140, dy = (y - h / 2.0) / 140;
      if (dx * dx + dy * dy >= 1) continue;
      const cv::Vec3f n(static_cast<float>(dx), static_cast<float>(dy), static_cast<float>(std::sqrt(1 - dx * dx - dy * dy)));
      const float len = static_cast<float>(0.6 + 0.3 * std::sin(0.3 * x) * std::cos(0.21 * y));
      truth.at<cv::Vec3f>(y, x) = n;
      field.at<cv::Vec3f>(y, x) = len * cv::normalize(n + cv::Vec3f(noise(rng), noise(rng), noise(rng)));
    }
  auto angle = [](const cv::Vec3f& a, const cv::Vec3f& b) {
    const double c = a.dot(b) / (cv::norm(a) * cv::norm(b) + 1e-30);
    return std::acos(std::clamp(c, -1.0, 1.0)) * 180 / M_PI;
  };
  for (double sigma : {kWideSigmaPx, 4.0, 6.0}) {
    cv::Mat fast, direct;
    gaussianFilter(field, fast, sigma, 2);
    const int r = kernelRadius(sigma);
    cv::GaussianBlur(field, direct, cv::Size(2 * r + 1, 2 * r + 1), sigma, sigma, cv::BORDER_REPLICATE);
    double sum = 0, worst = 0, err_fast = 0, err_direct = 0;
    int n = 0;
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x) {
        const cv::Vec3f t = truth.at<cv::Vec3f>(y, x);
        if (t == cv::Vec3f()) continue;
        const double a = angle(fast.at<cv::Vec3f>(y, x), direct.at<cv::Vec3f>(y, x));
        sum += a;
        worst = std::max(worst, a);
        err_fast += angle(fast.at<cv::Vec3f>(y, x), t);
        err_direct += angle(direct.at<cv::Vec3f>(y, x), t);
        ++n;
      }
    std::printf("sigma %.1f: fast vs direct mean %.4f deg, max %.4f deg; error against the truth: fast %.4f, direct %.4f deg\n",
                sigma, sum / n, worst, err_fast / n, err_direct / n);
    EXPECT_LT(sum / n, 0.1 * err_direct / n) << sigma;  // a tenth of the filter's own error
    EXPECT_LT(worst, 0.5) << sigma;
    EXPECT_LT(err_fast / n, 1.02 * err_direct / n) << sigma;
  }
}

// Bands on threads give the same result as one thread.
TEST(Gaussian, ThreadCountDoesNotChangeTheResult) {
  cv::Mat field(203, 157, CV_32FC3);
  cv::randu(field, cv::Scalar::all(-1), cv::Scalar::all(1));
  for (double sigma : {1.5, 5.0}) {
    cv::Mat one, three;
    gaussianFilter(field, one, sigma, 1);
    gaussianFilter(field, three, sigma, 3);
    EXPECT_EQ(cv::norm(one, three, cv::NORM_INF), 0.0) << sigma;
  }
}
