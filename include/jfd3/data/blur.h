// Synthetic camera-motion blur, PSNR and the paper's blur levels.
//
// Kernel: a straight camera motion during the exposure smears each scene point along a segment.
// motion_kernel(L, angle) is the exact area coverage, on the pixel grid, of a rectangle of length
// L (along the motion) and width 1 (across it) centred on the kernel's centre pixel, normalised
// to sum 1: horizontal L = 5 is [.2 .2 .2 .2 .2]; fractional lengths and oblique angles give
// partial coverage at the ends and edges (anti-aliased, sub-pixel, no shift of the image).
// L <= 1 is "no motion": the 1x1 identity. The angle is in degrees, counter-clockwise from the
// +x axis with y pointing up on screen (row index decreasing); the kernel is point-symmetric, so
// angle and angle + 180 are the same kernel.
//
// Blur levels (the paper's, by PSNR of the blurred frame against the sharp one):
//   severe [10, 20) dB, moderate [20, 22.5), mild [22.5, 32);
// outside them: "extreme" below 10 dB and "negligible" from 32 dB (infinite PSNR included).
#pragma once

#include <array>
#include <cstdint>
#include <limits>
#include <random>
#include <string>

#include <opencv2/core.hpp>

namespace jfd3 {
namespace data {

enum class BlurLevel { kExtreme, kSevere, kModerate, kMild, kNegligible };

// "severe", "moderate", "mild", "extreme", "negligible".
const char* blur_level_name(BlurLevel level);
// Inverse of blur_level_name; throws jfd3::Error for any other name.
BlurLevel blur_level_from_name(const std::string& name);
// The level of a PSNR value (dB); NaN is "extreme" (never produced by psnr()).
BlurLevel classify_psnr(double psnr_db);
// [lo, hi) of the three paper levels; throws for kExtreme / kNegligible.
std::array<double, 2> blur_level_range(BlurLevel level);

// The motion kernel, CV_32F, odd width and height (the smallest that hold the rectangle), sums
// to 1. Throws for a negative or non-finite length.
cv::Mat motion_kernel(double length, double angle_deg);

// Applies `kernel` (a point-symmetric, normalised CV_32F kernel) to every channel of `image`;
// border: cv::BORDER_REFLECT_101 (reflect) or cv::BORDER_REPLICATE. Result is CV_32F with the
// channels of `image`, in the image's intensity units.
cv::Mat filter_float(const cv::Mat& image, const cv::Mat& kernel, int border);

// PSNR of `a` against `b` (same size, type) in dB: 10 log10(peak^2 / MSE) over all pixels and
// channels; peak <= 0 means the depth's maximum (255 for 8-bit, 65535 for 16-bit, 1 for float).
// +infinity when the images are equal.
double psnr(const cv::Mat& a, const cv::Mat& b, double peak = 0);

// Seeded random numbers whose values do not depend on the standard library's distributions
// (uniform and normal are computed here), so a seed gives the same data on any platform.
class Rng {
 public:
  explicit Rng(uint64_t seed) : engine_(seed) {}
  double uniform();  // [0, 1), 53 random bits
  double uniform(double lo, double hi) { return lo + (hi - lo) * uniform(); }
  uint64_t below(uint64_t n);  // [0, n)
  double normal();             // standard normal (Box-Muller)
  std::mt19937_64& engine() { return engine_; }

 private:
  std::mt19937_64 engine_;
  double spare_ = 0;
  bool has_spare_ = false;
};
// A well-mixed 64-bit seed for item `index` of a run with seed `seed` (splitmix64 of both).
uint64_t derive_seed(uint64_t seed, uint64_t index, uint64_t stream = 0);

enum class LengthDistribution { kUniform, kLogUniform };
// How each blurred copy chooses its kernel length.
enum class LevelTargeting {
  kNone,      // length drawn from [length_min, length_max] by length_distribution
  kBalanced,  // target level by a random permutation of (severe, moderate, mild) per 3 items
  kMix,       // target level drawn with probabilities `mix`
  kFixed,     // target level = fixed_level
};

struct BlurOptions {
  double length_min = 1.0;   // px; in targeting mode the search range
  double length_max = 64.0;  // px
  LengthDistribution length_distribution = LengthDistribution::kUniform;
  double angle_min = 0.0;  // degrees, drawn uniformly in [angle_min, angle_max)
  double angle_max = 180.0;
  double noise_sigma = 0.0;  // Gaussian sensor noise, std. dev. in the image's units (DN)
  int border = cv::BORDER_REFLECT_101;
  double peak = 0.0;  // PSNR peak, <= 0: the depth's maximum
  LevelTargeting targeting = LevelTargeting::kNone;
  std::array<double, 3> mix = {1.0, 1.0, 1.0};  // severe, moderate, mild (normalised on use)
  BlurLevel fixed_level = BlurLevel::kModerate;
  // Targeting: the target PSNR is drawn in the middle 80% of the part of the level this frame
  // can reach (between its PSNR at length_max and at length_min); the length search stops
  // within `psnr_tolerance` dB of it or after `max_search_steps` blur evaluations.
  double psnr_tolerance = 0.05;
  int max_search_steps = 24;
  uint64_t seed = 0;
};

struct BlurResult {
  cv::Mat blurred;  // the depth and channels of the sharp input
  double length = 0, angle_deg = 0;
  int kernel_width = 1, kernel_height = 1;
  double psnr = 0;  // dB, of `blurred` (after noise and rounding) against the sharp frame
  BlurLevel level = BlurLevel::kNegligible;
  bool targeted = false;
  BlurLevel target_level = BlurLevel::kNegligible;
  double target_psnr = 0;
  bool target_reached = true;  // false: the level was out of reach, `level` says what was made
  int search_steps = 0;
};

// The target level of item `item` (0, 1, 2, ...) under `options`, drawn from the options' seed;
// for kNone, kNegligible. Balanced: items 3b, 3b+1, 3b+2 get a permutation of the three levels.
BlurLevel target_level_for(const BlurOptions& options, uint64_t item);

// Blurs one sharp frame (8-bit or 16-bit, 1 to 4 channels). Every random choice comes from
// derive_seed(options.seed, item), so the result depends on nothing but these three arguments.
// Targeting: the angle is drawn, both ends of [max(1, length_min), length_max] are evaluated,
// the target PSNR is drawn in the reachable part of the level, and the length is searched by
// bisection in log length. When no length reaches the level (even length_max blurs too little,
// as on a nearly flat frame, or length_min too much), the end closest to the level is used,
// target_reached is false and `level` says what was made.
BlurResult synthesize_blur(const cv::Mat& sharp, const BlurOptions& options, uint64_t item);

}  // namespace data
}  // namespace jfd3
