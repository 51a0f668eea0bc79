// Signal-to-clutter ratio of a target against its surrounding background, as the paper uses it:
//
//   SCR = |mu_t - mu_b| / sigma_b
//
// mu_t: mean intensity over the target region = the pixels whose centres lie in the box
// [x, x + w) x [y, y + h); mu_b, sigma_b: mean and (population) standard deviation over the
// background ring = the pixels whose centres lie in the box grown by `margin` on every side,
// minus the target region, clipped to the image. Pixel (row r, column c) has its centre at
// (c + .5, r + .5), the COCO convention where an image spans [0, W] x [0, H]. Multi-channel
// images use the mean over channels. Works for any cv::Mat depth, so for images and for float
// feature maps alike (give the box in the map's pixels).
#pragma once

#include <cstdint>
#include <string>

#include <opencv2/core.hpp>

namespace jfd3 {
namespace data {

struct ScrResult {
  double mu_target = 0, mu_background = 0, sigma_background = 0;
  double scr = 0;  // +inf when sigma_background is 0 and the means differ, 0 when both are 0
  int64_t target_pixels = 0, background_pixels = 0;
  // false when the target region or the ring is empty, or sigma_background is 0: no ratio.
  bool valid = false;
};

ScrResult signal_to_clutter(const cv::Mat& image, double x, double y, double w, double h,
                            double margin = 20.0);

// Reads a NumPy .npy array (little-endian float32/float64/uint8/uint16, C order) as a
// single-channel CV_32F map: shape [H, W], or [C, H, W] / [1, C, H, W] averaged over C (how a
// dumped feature map is looked at as one picture). Throws jfd3::Error(path, ...) otherwise.
cv::Mat read_npy_map(const std::string& path);

}  // namespace data
}  // namespace jfd3
