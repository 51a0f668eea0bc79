#include "jfd3/data/blur.h"

#include <algorithm>
#include <cmath>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "jfd3/error.h"

namespace jfd3 {
namespace data {
namespace {

constexpr double kPi = 3.14159265358979323846;

struct Point {
  double x, y;
};

// Sutherland-Hodgman: the part of convex polygon `in` where sign * (coord - bound) <= 0.
std::vector<Point> clip(const std::vector<Point>& in, bool along_x, double bound, double sign) {
  std::vector<Point> out;
  const size_t n = in.size();
  auto inside = [&](const Point& p) { return sign * ((along_x ? p.x : p.y) - bound) <= 0; };
  for (size_t i = 0; i < n; ++i) {
    const Point& a = in[i];
    const Point& b = in[(i + 1) % n];
    const bool ia = inside(a), ib = inside(b);
    if (ia) out.push_back(a);
    if (ia != ib) {
      const double ca = along_x ? a.x : a.y, cb = along_x ? b.x : b.y;
      const double s = (bound - ca) / (cb - ca);
      out.push_back({a.x + s * (b.x - a.x), a.y + s * (b.y - a.y)});
    }
  }
  return out;
}

double polygon_area(const std::vector<Point>& p) {
  double twice = 0;
  for (size_t i = 0; i < p.size(); ++i) {
    const Point& a = p[i];
    const Point& b = p[(i + 1) % p.size()];
    twice += a.x * b.y - b.x * a.y;
  }
  return std::fabs(twice) / 2;
}

double depth_max(int depth) {
  switch (depth) {
    case CV_8U:
      return 255.0;
    case CV_16U:
      return 65535.0;
    case CV_8S:
      return 127.0;
    case CV_16S:
      return 32767.0;
    default:
      return 1.0;
  }
}

uint64_t splitmix64(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

// Random streams of one item, so that adding a draw to one never shifts another.
enum Stream : uint64_t { kKernelStream = 0, kNoiseStream = 1, kBlockStream = 2, kMixStream = 3 };

void check_options(const BlurOptions& o) {
  if (!(o.length_min >= 0) || !(o.length_max >= o.length_min) || !std::isfinite(o.length_max)) {
    throw Error("blur options", "need 0 <= length_min <= length_max (finite)");
  }
  if (o.length_distribution == LengthDistribution::kLogUniform && !(o.length_min > 0)) {
    throw Error("blur options", "a log-uniform length needs length_min > 0");
  }
  if (!(o.noise_sigma >= 0)) throw Error("blur options", "noise sigma must be >= 0");
  if (!(o.angle_max >= o.angle_min)) throw Error("blur options", "need angle_min <= angle_max");
  if (o.targeting != LevelTargeting::kNone && o.length_max < 1) {
    throw Error("blur options", "level targeting needs length_max >= 1");
  }
  if (o.targeting == LevelTargeting::kMix) {
    const double sum = o.mix[0] + o.mix[1] + o.mix[2];
    if (!(o.mix[0] >= 0 && o.mix[1] >= 0 && o.mix[2] >= 0 && sum > 0)) {
      throw Error("blur options", "level mix must be three non-negative weights, not all 0");
    }
  }
  if (o.targeting == LevelTargeting::kFixed) blur_level_range(o.fixed_level);
}

}  // namespace

const char* blur_level_name(BlurLevel level) {
  switch (level) {
    case BlurLevel::kExtreme:
      return "extreme";
    case BlurLevel::kSevere:
      return "severe";
    case BlurLevel::kModerate:
      return "moderate";
    case BlurLevel::kMild:
      return "mild";
    case BlurLevel::kNegligible:
      return "negligible";
  }
  return "?";
}

BlurLevel blur_level_from_name(const std::string& name) {
  for (BlurLevel l : {BlurLevel::kExtreme, BlurLevel::kSevere, BlurLevel::kModerate,
                      BlurLevel::kMild, BlurLevel::kNegligible}) {
    if (name == blur_level_name(l)) return l;
  }
  throw Error("", "unknown blur level \"" + name + "\" (expected severe, moderate or mild)");
}

BlurLevel classify_psnr(double p) {
  if (!(p >= 10.0)) return BlurLevel::kExtreme;
  if (p < 20.0) return BlurLevel::kSevere;
  if (p < 22.5) return BlurLevel::kModerate;
  if (p < 32.0) return BlurLevel::kMild;
  return BlurLevel::kNegligible;
}

std::array<double, 2> blur_level_range(BlurLevel level) {
  switch (level) {
    case BlurLevel::kSevere:
      return {10.0, 20.0};
    case BlurLevel::kModerate:
      return {20.0, 22.5};
    case BlurLevel::kMild:
      return {22.5, 32.0};
    default:
      throw Error("", std::string("\"") + blur_level_name(level) +
                          "\" is not a target level (expected severe, moderate or mild)");
  }
}

cv::Mat motion_kernel(double length, double angle_deg) {
  if (!(length >= 0) || !std::isfinite(length) || !std::isfinite(angle_deg)) {
    throw Error("motion_kernel", "length must be finite and >= 0, angle finite");
  }
  if (length <= 1.0) return cv::Mat::ones(1, 1, CV_32F);
  const double a = angle_deg * kPi / 180.0;
  // Image coordinates: x to the right, y (rows) down; the motion direction is (cos, -sin).
  const double ux = std::cos(a), uy = -std::sin(a);
  const double vx = -uy, vy = ux;  // across the motion
  const double hl = length / 2, hw = 0.5;
  const std::vector<Point> rect = {{hl * ux + hw * vx, hl * uy + hw * vy},
                                   {-hl * ux + hw * vx, -hl * uy + hw * vy},
                                   {-hl * ux - hw * vx, -hl * uy - hw * vy},
                                   {hl * ux - hw * vx, hl * uy - hw * vy}};
  // Pixel j covers [j - .5, j + .5]; it can touch the rectangle while j - .5 < extent. The slack
  // keeps cos(90 deg) = 6e-17 from adding a column of zeros.
  const double ex = hl * std::fabs(ux) + hw * std::fabs(vx);
  const double ey = hl * std::fabs(uy) + hw * std::fabs(vy);
  const int rx = std::max(0, static_cast<int>(std::ceil(ex + 0.5 - 1e-9)) - 1);
  const int ry = std::max(0, static_cast<int>(std::ceil(ey + 0.5 - 1e-9)) - 1);
  cv::Mat1d k(2 * ry + 1, 2 * rx + 1, 0.0);
  double total = 0;
  for (int i = -ry; i <= ry; ++i) {
    for (int j = -rx; j <= rx; ++j) {
      std::vector<Point> p = clip(rect, true, j + 0.5, 1);
      p = clip(p, true, j - 0.5, -1);
      p = clip(p, false, i + 0.5, 1);
      p = clip(p, false, i - 0.5, -1);
      const double area = p.size() >= 3 ? polygon_area(p) : 0.0;
      k(i + ry, j + rx) = area;
      total += area;
    }
  }
  cv::Mat kernel;
  cv::Mat(k / total).convertTo(kernel, CV_32F);
  return kernel;
}

cv::Mat filter_float(const cv::Mat& image, const cv::Mat& kernel, int border) {
  if (border != cv::BORDER_REFLECT_101 && border != cv::BORDER_REPLICATE) {
    throw Error("filter_float", "border must be reflect (BORDER_REFLECT_101) or replicate");
  }
  cv::Mat src, dst;
  image.convertTo(src, CV_MAKETYPE(CV_32F, image.channels()));
  if (kernel.total() == 1) return src;  // identity: skip the filter (exact)
  // filter2D correlates; the kernel is point-symmetric, so this is the convolution.
  cv::filter2D(src, dst, CV_32F, kernel, cv::Point(-1, -1), 0, border);
  return dst;
}

double psnr(const cv::Mat& a, const cv::Mat& b, double peak) {
  if (a.size() != b.size() || a.type() != b.type()) {
    throw Error("psnr", "images differ in size or type");
  }
  if (peak <= 0) peak = depth_max(a.depth());
  const double sse = cv::norm(a, b, cv::NORM_L2SQR);
  if (sse == 0) return std::numeric_limits<double>::infinity();
  const double mse = sse / (static_cast<double>(a.total()) * a.channels());
  return 10.0 * std::log10(peak * peak / mse);
}

double Rng::uniform() { return static_cast<double>(engine_() >> 11) * 0x1.0p-53; }

uint64_t Rng::below(uint64_t n) { return n ? engine_() % n : 0; }

double Rng::normal() {
  if (has_spare_) {
    has_spare_ = false;
    return spare_;
  }
  double u1 = uniform();
  while (u1 <= 0) u1 = uniform();
  const double u2 = uniform();
  const double r = std::sqrt(-2.0 * std::log(u1));
  spare_ = r * std::sin(2 * kPi * u2);
  has_spare_ = true;
  return r * std::cos(2 * kPi * u2);
}

uint64_t derive_seed(uint64_t seed, uint64_t index, uint64_t stream) {
  return splitmix64(splitmix64(splitmix64(seed) ^ index) ^ (stream * 0xD6E8FEB86659FD93ull));
}

BlurLevel target_level_for(const BlurOptions& o, uint64_t item) {
  static const BlurLevel kLevels[3] = {BlurLevel::kSevere, BlurLevel::kModerate, BlurLevel::kMild};
  switch (o.targeting) {
    case LevelTargeting::kNone:
      return BlurLevel::kNegligible;
    case LevelTargeting::kFixed:
      return o.fixed_level;
    case LevelTargeting::kBalanced: {
      Rng rng(derive_seed(o.seed, item / 3, kBlockStream));
      BlurLevel perm[3] = {kLevels[0], kLevels[1], kLevels[2]};
      for (int i = 2; i > 0; --i) std::swap(perm[i], perm[rng.below(i + 1)]);
      return perm[item % 3];
    }
    case LevelTargeting::kMix: {
      Rng rng(derive_seed(o.seed, item, kMixStream));
      const double u = rng.uniform() * (o.mix[0] + o.mix[1] + o.mix[2]);
      if (u < o.mix[0]) return kLevels[0];
      if (u < o.mix[0] + o.mix[1]) return kLevels[1];
      return kLevels[2];
    }
  }
  return BlurLevel::kNegligible;
}

BlurResult synthesize_blur(const cv::Mat& sharp, const BlurOptions& o, uint64_t item) {
  check_options(o);
  if (sharp.empty()) throw Error("synthesize_blur", "empty image");
  if (sharp.depth() != CV_8U && sharp.depth() != CV_16U) {
    throw Error("synthesize_blur", "expected an 8-bit or 16-bit image");
  }
  Rng rng(derive_seed(o.seed, item, kKernelStream));
  BlurResult res;
  res.angle_deg = rng.uniform(o.angle_min, o.angle_max);

  cv::Mat noise;
  if (o.noise_sigma > 0) {
    Rng noise_rng(derive_seed(o.seed, item, kNoiseStream));
    noise.create(sharp.rows, sharp.cols * sharp.channels(), CV_32F);
    for (int r = 0; r < noise.rows; ++r) {
      float* row = noise.ptr<float>(r);
      for (int c = 0; c < noise.cols; ++c) {
        row[c] = static_cast<float>(o.noise_sigma * noise_rng.normal());
      }
    }
    noise = noise.reshape(sharp.channels(), sharp.rows);
  }

  // One candidate: blur, add the item's noise, round back to the input's depth, measure.
  struct Candidate {
    double length = 0, psnr = 0;
    cv::Mat image, kernel;
  };
  auto make = [&](double length) {
    Candidate c;
    c.length = length;
    c.kernel = motion_kernel(length, res.angle_deg);
    cv::Mat f = filter_float(sharp, c.kernel, o.border);
    if (!noise.empty()) f += noise;
    f.convertTo(c.image, sharp.type());  // rounds to nearest and saturates
    c.psnr = psnr(c.image, sharp, o.peak);
    ++res.search_steps;
    return c;
  };

  Candidate chosen;
  const BlurLevel target = target_level_for(o, item);
  if (o.targeting == LevelTargeting::kNone) {
    double length;
    if (o.length_distribution == LengthDistribution::kLogUniform) {
      length = std::exp(rng.uniform(std::log(o.length_min), std::log(o.length_max)));
    } else {
      length = rng.uniform(o.length_min, o.length_max);
    }
    chosen = make(length);
    res.search_steps = 0;
  } else {
    res.targeted = true;
    res.target_level = target;
    const std::array<double, 2> band = blur_level_range(target);
    const double u = rng.uniform();
    auto in_band = [&](double p) { return p >= band[0] && p < band[1]; };
    // Distance of a PSNR from the band (0 inside), to choose the honest fallback.
    auto off_band = [&](double p) {
      return p < band[0] ? band[0] - p : (p >= band[1] ? p - band[1] : 0.0);
    };
    double t = 0;
    bool have_in = false, have_out = false;
    Candidate best_in, best_out;
    auto consider = [&](const Candidate& c) {
      if (in_band(c.psnr)) {
        if (!have_in || std::fabs(c.psnr - t) < std::fabs(best_in.psnr - t)) best_in = c;
        have_in = true;
      } else if (!have_out || off_band(c.psnr) < off_band(best_out.psnr)) {
        best_out = c;
        have_out = true;
      }
    };
    // The ends of the length range bound the PSNR this frame can reach. The target is drawn in
    // the middle 80% of the part of the level that is reachable, so a frame whose strongest
    // blur only just enters a level spreads over that part instead of piling up at length_max.
    const double lo_len = std::max(1.0, o.length_min), hi_len = o.length_max;
    const Candidate hi = make(hi_len), lo = make(lo_len);
    const double reach_lo = std::max(band[0], hi.psnr);
    const double reach_hi = std::min(band[1], lo.psnr);
    if (reach_lo < reach_hi) {
      t = reach_lo + (reach_hi - reach_lo) * (0.1 + 0.8 * u);
    } else {
      t = hi.psnr >= band[1] ? band[1] : band[0];  // out of reach: the nearer edge of the level
    }
    res.target_psnr = t;
    consider(hi);
    consider(lo);
    if (reach_lo < reach_hi) {
      // PSNR falls (almost monotonically) with length; bisect in log length.
      double x_lo = std::log(lo_len), x_hi = std::log(hi_len);
      while (res.search_steps < o.max_search_steps) {
        const Candidate mid = make(std::exp((x_lo + x_hi) / 2));
        consider(mid);
        if (in_band(mid.psnr) && std::fabs(mid.psnr - t) < o.psnr_tolerance) break;
        (mid.psnr > t ? x_lo : x_hi) = std::log(mid.length);
      }
    }
    res.target_reached = have_in;
    chosen = have_in ? best_in : best_out;
  }
  res.blurred = chosen.image;
  res.length = chosen.length;
  res.kernel_width = chosen.kernel.cols;
  res.kernel_height = chosen.kernel.rows;
  res.psnr = chosen.psnr;
  res.level = classify_psnr(chosen.psnr);
  return res;
}

}  // namespace data
}  // namespace jfd3
