// Camera frame -> model input [3,H,W] (DESIGN.md "Input sizes"; jfd3_spec.md §1.1, §5 item 24).
//
// Accepted frames (cv::Mat): 8-bit grey (CV_8UC1), 8-bit colour (CV_8UC3, BGR as OpenCV
// decodes), 16-bit grey (CV_16UC1, raw IR counts) and 32-bit float grey (CV_32FC1, e.g. radiometric
// temperatures). Anything else is refused with jfd3::Error.
//   8-bit:  v / 255, as trained.
//   16-bit and float: a percentile stretch, (v − p_low) / (p_high − p_low) clipped to [0, 1],
//           because the scene occupies a narrow, drifting band of the sensor's range. Percentiles
//           are nearest-rank over all pixels (a 65,536-bin histogram for 16-bit). Float frames
//           with NaN or Inf are refused.
//   grey is replicated to the 3 channels; BGR becomes RGB.
// Size: a frame whose H and W are multiples of 32 runs natively (unless a fixed input size is
// set); others are resized to the nearest multiples of 32 ("stretch", DEIM's square-resize
// convention) or letterboxed (aspect kept, padded with 0 at the right/bottom). The returned
// mapping takes model-input pixels back to frame pixels.
#pragma once

#include <cstdint>
#include <vector>

#include <opencv2/core.hpp>

#include "jfd3/tensor.h"

namespace jfd3 {

enum class ResizePolicy { kStretch, kLetterbox };

struct PreprocessOptions {
  double stretch_low_percent = 1.0;    // 16-bit / float stretch, percent of pixels below black
  double stretch_high_percent = 99.9;  // ... and below white
  ResizePolicy resize = ResizePolicy::kStretch;
  int64_t input_h = 0, input_w = 0;  // a fixed model input size; 0 = from the frame
  int64_t max_pixels = 4096 * 4096;  // larger frames are refused (a corrupt header, not a camera)
};

// x_frame = x_input · scale_x + offset_x (same for y).
struct InputMapping {
  double scale_x = 1, scale_y = 1, offset_x = 0, offset_y = 0;
};

class Preprocessor {
 public:
  explicit Preprocessor(PreprocessOptions options = {}) : opt_(options) {}
  const PreprocessOptions& options() const { return opt_; }
  void set_options(const PreprocessOptions& o) { opt_ = o; }

  // The model input size for a frame of h × w.
  void input_size(int64_t h, int64_t w, int64_t* in_h, int64_t* in_w) const;
  // Writes the model input into `out` (reshaped to [3, in_h, in_w]). Throws jfd3::Error for an
  // empty, oversized or unsupported frame, or non-finite values. Allocation-free once the sizes
  // repeat.
  InputMapping run(const cv::Mat& frame, Tensor& out);

 private:
  void to_unit_grey(const cv::Mat& frame);  // -> unit_ (CV_32FC1) for grey inputs

  PreprocessOptions opt_;
  std::vector<uint32_t> histogram_;
  std::vector<float> float_scratch_;
  cv::Mat unit_, unit_rgb_, resized_;
};

}  // namespace jfd3
