#include "jfd3/data/scr.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>
#include <limits>
#include <vector>

#include "jfd3/error.h"

namespace jfd3 {
namespace data {
namespace {

// The pixel index range [first, last) whose centres i + .5 lie in [lo, hi), clipped to [0, n).
void centre_range(double lo, double hi, int n, int& first, int& last) {
  first = std::max(0, static_cast<int>(std::ceil(lo - 0.5)));
  last = std::min(n, static_cast<int>(std::ceil(hi - 0.5)));
  if (last < first) last = first;
}

}  // namespace

ScrResult signal_to_clutter(const cv::Mat& image, double x, double y, double w, double h,
                            double margin) {
  if (image.empty()) throw Error("signal_to_clutter", "empty image");
  if (!(w >= 0 && h >= 0 && margin >= 0) || !std::isfinite(x + y + w + h + margin)) {
    throw Error("signal_to_clutter", "box and margin must be finite, w, h, margin >= 0");
  }
  cv::Mat grey;
  image.convertTo(grey, CV_MAKETYPE(CV_64F, image.channels()));
  if (grey.channels() > 1) {
    cv::Mat mean;
    cv::reduce(grey.reshape(1, static_cast<int>(grey.total())), mean, 1, cv::REDUCE_AVG);
    grey = mean.reshape(1, image.rows);
  }
  int tc0, tc1, tr0, tr1, oc0, oc1, or0, or1;
  centre_range(x, x + w, grey.cols, tc0, tc1);
  centre_range(y, y + h, grey.rows, tr0, tr1);
  centre_range(x - margin, x + w + margin, grey.cols, oc0, oc1);
  centre_range(y - margin, y + h + margin, grey.rows, or0, or1);

  ScrResult s;
  double t_sum = 0, b_sum = 0, b_sq = 0;
  for (int r = or0; r < or1; ++r) {
    const double* row = grey.ptr<double>(r);
    const bool target_row = r >= tr0 && r < tr1;
    for (int c = oc0; c < oc1; ++c) {
      if (target_row && c >= tc0 && c < tc1) {
        t_sum += row[c];
        ++s.target_pixels;
      } else {
        b_sum += row[c];
        ++s.background_pixels;
      }
    }
  }
  if (s.target_pixels == 0 || s.background_pixels == 0) return s;
  s.mu_target = t_sum / static_cast<double>(s.target_pixels);
  s.mu_background = b_sum / static_cast<double>(s.background_pixels);
  // Two-pass variance: the sums of squares of 16-bit data lose digits in one pass.
  for (int r = or0; r < or1; ++r) {
    const double* row = grey.ptr<double>(r);
    const bool target_row = r >= tr0 && r < tr1;
    for (int c = oc0; c < oc1; ++c) {
      if (target_row && c >= tc0 && c < tc1) continue;
      const double d = row[c] - s.mu_background;
      b_sq += d * d;
    }
  }
  s.sigma_background = std::sqrt(b_sq / static_cast<double>(s.background_pixels));
  const double diff = std::fabs(s.mu_target - s.mu_background);
  if (s.sigma_background > 0) {
    s.scr = diff / s.sigma_background;
    s.valid = true;
  } else {
    s.scr = diff > 0 ? std::numeric_limits<double>::infinity() : 0.0;
  }
  return s;
}

cv::Mat read_npy_map(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw Error(path, "cannot open");
  char magic[8];
  in.read(magic, 8);
  if (!in || std::memcmp(magic, "\x93NUMPY", 6) != 0) throw Error(path, "not a .npy file");
  const int major = static_cast<unsigned char>(magic[6]);
  uint32_t header_len = 0;
  if (major == 1) {
    unsigned char b[2];
    in.read(reinterpret_cast<char*>(b), 2);
    header_len = b[0] | (b[1] << 8);
  } else if (major == 2 || major == 3) {
    unsigned char b[4];
    in.read(reinterpret_cast<char*>(b), 4);
    header_len = b[0] | (b[1] << 8) | (b[2] << 16) | (static_cast<uint32_t>(b[3]) << 24);
  } else {
    throw Error(path, "unsupported .npy version " + std::to_string(major));
  }
  if (!in || header_len > (1u << 20)) throw Error(path, "bad .npy header length");
  std::string header(header_len, '\0');
  in.read(&header[0], header_len);
  if (!in) throw Error(path, "truncated .npy header");

  auto value_of = [&](const std::string& key) {
    const size_t k = header.find("'" + key + "'");
    if (k == std::string::npos) throw Error(path, ".npy header has no " + key);
    size_t v = header.find(':', k);
    if (v == std::string::npos) throw Error(path, "bad .npy header");
    ++v;
    while (v < header.size() && header[v] == ' ') ++v;
    return v;
  };
  size_t p = value_of("descr");
  const char quote = header[p];
  const size_t end = header.find(quote, p + 1);
  const std::string descr = header.substr(p + 1, end - p - 1);
  p = value_of("fortran_order");
  if (header.compare(p, 4, "True") == 0) throw Error(path, "Fortran-order .npy is not supported");
  p = value_of("shape");
  const size_t close = header.find(')', p);
  std::vector<int64_t> shape;
  for (size_t i = p + 1; i < close;) {
    while (i < close && (header[i] == ' ' || header[i] == ',')) ++i;
    if (i >= close) break;
    shape.push_back(std::stoll(header.substr(i, close - i)));
    while (i < close && header[i] != ',') ++i;
  }
  int64_t channels = 1, rows = 0, cols = 0;
  if (shape.size() == 2) {
    rows = shape[0], cols = shape[1];
  } else if (shape.size() == 3) {
    channels = shape[0], rows = shape[1], cols = shape[2];
  } else if (shape.size() == 4 && shape[0] == 1) {
    channels = shape[1], rows = shape[2], cols = shape[3];
  } else {
    throw Error(path, "expected a [H, W], [C, H, W] or [1, C, H, W] array");
  }
  if (channels <= 0 || rows <= 0 || cols <= 0 || rows * cols > (int64_t{1} << 28)) {
    throw Error(path, "bad .npy shape");
  }
  int depth;
  size_t elem;
  if (descr == "<f4") {
    depth = CV_32F, elem = 4;
  } else if (descr == "<f8") {
    depth = CV_64F, elem = 8;
  } else if (descr == "|u1") {
    depth = CV_8U, elem = 1;
  } else if (descr == "<u2") {
    depth = CV_16U, elem = 2;
  } else {
    throw Error(path, "unsupported .npy dtype " + descr + " (expected <f4, <f8, |u1 or <u2)");
  }
  cv::Mat sum = cv::Mat::zeros(static_cast<int>(rows), static_cast<int>(cols), CV_64F);
  cv::Mat plane(static_cast<int>(rows), static_cast<int>(cols), depth);
  const size_t plane_bytes = static_cast<size_t>(rows * cols) * elem;
  for (int64_t c = 0; c < channels; ++c) {
    in.read(reinterpret_cast<char*>(plane.data), static_cast<std::streamsize>(plane_bytes));
    if (!in) throw Error(path, "truncated .npy data");
    cv::Mat d;
    plane.convertTo(d, CV_64F);
    sum += d;
  }
  cv::Mat out;
  sum.convertTo(out, CV_32F, 1.0 / static_cast<double>(channels));
  return out;
}

}  // namespace data
}  // namespace jfd3
