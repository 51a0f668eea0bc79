#include "jfd3/preprocess.h"

#include <algorithm>
#include <cmath>
#include <string>

#include <opencv2/imgproc.hpp>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

int64_t nearest_multiple_of_32(int64_t v) { return std::max<int64_t>(32, (v + 16) / 32 * 32); }

std::string mat_type_name(const cv::Mat& m) {
  static const char* depths[] = {"8U", "8S", "16U", "16S", "32S", "32F", "64F", "16F"};
  return std::string("CV_") + depths[m.depth()] + "C" + std::to_string(m.channels());
}

}  // namespace

void Preprocessor::input_size(int64_t h, int64_t w, int64_t* in_h, int64_t* in_w) const {
  if (opt_.input_h > 0 && opt_.input_w > 0) {
    *in_h = opt_.input_h;
    *in_w = opt_.input_w;
  } else if (h % 32 == 0 && w % 32 == 0) {
    *in_h = h;
    *in_w = w;
  } else {
    *in_h = nearest_multiple_of_32(h);
    *in_w = nearest_multiple_of_32(w);
  }
}

void Preprocessor::to_unit_grey(const cv::Mat& frame) {
  unit_.create(frame.rows, frame.cols, CV_32FC1);
  const double lo_q = opt_.stretch_low_percent / 100.0, hi_q = opt_.stretch_high_percent / 100.0;
  const int64_t n = static_cast<int64_t>(frame.rows) * frame.cols;
  // Nearest-rank percentile: the value of the k-th smallest pixel, k = round(q·(n−1)).
  const int64_t k_lo = static_cast<int64_t>(std::llround(lo_q * (n - 1)));
  const int64_t k_hi = static_cast<int64_t>(std::llround(hi_q * (n - 1)));
  double lo = 0, hi = 1;
  if (frame.depth() == CV_16U) {
    histogram_.assign(65536, 0);
    for (int r = 0; r < frame.rows; ++r) {
      const uint16_t* p = frame.ptr<uint16_t>(r);
      for (int c = 0; c < frame.cols; ++c) ++histogram_[p[c]];
    }
    int64_t seen = 0;
    bool have_lo = false;
    for (int v = 0; v < 65536; ++v) {
      seen += histogram_[v];
      if (!have_lo && seen > k_lo) {
        lo = v;
        have_lo = true;
      }
      if (seen > k_hi) {
        hi = v;
        break;
      }
    }
    const float scale = static_cast<float>(1.0 / std::max(hi - lo, 1.0));
    for (int r = 0; r < frame.rows; ++r) {
      const uint16_t* p = frame.ptr<uint16_t>(r);
      float* q = unit_.ptr<float>(r);
      for (int c = 0; c < frame.cols; ++c) {
        q[c] = std::min(1.0f, std::max(0.0f, (p[c] - static_cast<float>(lo)) * scale));
      }
    }
    return;
  }
  if (frame.depth() == CV_32F) {
    float_scratch_.resize(static_cast<std::size_t>(n));
    for (int r = 0; r < frame.rows; ++r) {
      const float* p = frame.ptr<float>(r);
      for (int c = 0; c < frame.cols; ++c) {
        if (!std::isfinite(p[c])) {
          throw Error("preprocess", "frame has a NaN or Inf pixel at (" + std::to_string(c) + ", " +
                                        std::to_string(r) + ")");
        }
        float_scratch_[static_cast<std::size_t>(r) * frame.cols + c] = p[c];
      }
    }
    auto at = [&](int64_t k) {
      std::nth_element(float_scratch_.begin(), float_scratch_.begin() + k, float_scratch_.end());
      return static_cast<double>(float_scratch_[k]);
    };
    lo = at(k_lo);
    hi = at(k_hi);
    const float scale = static_cast<float>(1.0 / std::max(hi - lo, 1e-12));
    for (int r = 0; r < frame.rows; ++r) {
      const float* p = frame.ptr<float>(r);
      float* q = unit_.ptr<float>(r);
      for (int c = 0; c < frame.cols; ++c) {
        q[c] = std::min(1.0f, std::max(0.0f, (p[c] - static_cast<float>(lo)) * scale));
      }
    }
    return;
  }
  frame.convertTo(unit_, CV_32F, 1.0 / 255.0);  // 8-bit grey
}

InputMapping Preprocessor::run(const cv::Mat& frame, Tensor& out) {
  if (frame.empty() || frame.rows <= 0 || frame.cols <= 0) {
    throw Error("preprocess", "empty frame (0 pixels)");
  }
  if (static_cast<int64_t>(frame.rows) * frame.cols > opt_.max_pixels) {
    throw Error("preprocess", "frame " + std::to_string(frame.cols) + "x" +
                                  std::to_string(frame.rows) + " exceeds the limit of " +
                                  std::to_string(opt_.max_pixels) + " pixels");
  }
  const int type = frame.type();
  const bool grey = type == CV_8UC1 || type == CV_16UC1 || type == CV_32FC1;
  if (!grey && type != CV_8UC3) {
    throw Error("preprocess",
                "unsupported pixel format " + mat_type_name(frame) +
                    ": expected 8-bit grey or BGR, 16-bit grey, or 32-bit float grey");
  }
  // Unit-range image at the frame's size: grey stays one channel (CV_32FC1) and is replicated
  // into the three planes only at the end, which spares a 3-channel copy of the frame (resizing
  // per channel gives the same values either way); BGR becomes RGB (CV_32FC3).
  if (grey) {
    to_unit_grey(frame);
  } else {
    frame.convertTo(unit_, CV_32F, 1.0 / 255.0);
    cv::cvtColor(unit_, unit_rgb_, cv::COLOR_BGR2RGB);
  }

  int64_t in_h, in_w;
  input_size(frame.rows, frame.cols, &in_h, &in_w);
  InputMapping map;
  const cv::Mat* src = grey ? &unit_ : &unit_rgb_;
  int64_t content_w = in_w, content_h = in_h;
  if (in_h != frame.rows || in_w != frame.cols) {
    if (opt_.resize == ResizePolicy::kLetterbox) {
      const double s =
          std::min(static_cast<double>(in_w) / frame.cols, static_cast<double>(in_h) / frame.rows);
      content_w = std::max<int64_t>(1, std::llround(frame.cols * s));
      content_h = std::max<int64_t>(1, std::llround(frame.rows * s));
    }
    cv::resize(*src, resized_, cv::Size(static_cast<int>(content_w), static_cast<int>(content_h)),
               0, 0, cv::INTER_LINEAR);
    src = &resized_;
    map.scale_x = static_cast<double>(frame.cols) / content_w;
    map.scale_y = static_cast<double>(frame.rows) / content_h;
  }
  // HWC -> CHW planes; the letterbox margin is 0.
  out.reshape(Shape{3, in_h, in_w});
  if (content_w != in_w || content_h != in_h) out.fill(0.0f);
  const int64_t plane = in_h * in_w;
  for (int64_t r = 0; r < content_h; ++r) {
    const float* p = src->ptr<float>(static_cast<int>(r));
    float* r0 = out.data() + r * in_w;
    float* r1 = r0 + plane;
    float* r2 = r1 + plane;
    if (grey) {
      std::copy(p, p + content_w, r0);
      std::copy(p, p + content_w, r1);
      std::copy(p, p + content_w, r2);
      continue;
    }
    for (int64_t c = 0; c < content_w; ++c) {
      r0[c] = p[3 * c];
      r1[c] = p[3 * c + 1];
      r2[c] = p[3 * c + 2];
    }
  }
  return map;
}

}  // namespace jfd3
