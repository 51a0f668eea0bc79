#include "jfd3_ros/frame_conversion.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#include <sensor_msgs/image_encodings.h>
#include <opencv2/imgproc.hpp>

namespace jfd3_ros {
namespace {

namespace enc = sensor_msgs::image_encodings;

bool host_is_big_endian() {
  const uint16_t one = 1;
  uint8_t first = 0;
  std::memcpy(&first, &one, 1);
  return first == 0;
}

// OpenCV type and bytes per pixel of an accepted encoding.
int cv_type_of(const std::string& encoding) {
  if (encoding == enc::MONO8) return CV_8UC1;
  if (encoding == enc::MONO16 || encoding == enc::TYPE_16UC1) return CV_16UC1;
  if (encoding == enc::BGR8 || encoding == enc::RGB8) return CV_8UC3;
  return -1;
}

std::string size_text(uint32_t w, uint32_t h) {
  return std::to_string(w) + "x" + std::to_string(h);
}

}  // namespace

bool supported_encoding(const std::string& encoding) { return cv_type_of(encoding) >= 0; }

cv::Mat image_to_mat(const sensor_msgs::Image& msg, const FrameLimits& limits, cv::Mat& scratch) {
  if (msg.width == 0 || msg.height == 0)
    throw FrameError("empty image (" + size_text(msg.width, msg.height) +
                     "): width and height must be positive");
  const int type = cv_type_of(msg.encoding);
  if (type < 0)
    throw FrameError("unsupported encoding '" + msg.encoding +
                     "' (expected mono8, mono16, 16UC1, bgr8 or rgb8)");
  // In 64 unsigned bits: two 32-bit sizes multiply without overflow.
  const uint64_t pixels = static_cast<uint64_t>(msg.width) * msg.height;
  if (limits.max_pixels < 0 || pixels > static_cast<uint64_t>(limits.max_pixels))
    throw FrameError("image " + size_text(msg.width, msg.height) + " has " +
                     std::to_string(pixels) +
                     " pixels, more than ~max_pixels = " + std::to_string(limits.max_pixels));
  const size_t pixel_bytes = CV_ELEM_SIZE(type);
  const size_t row_bytes = static_cast<size_t>(msg.width) * pixel_bytes;
  if (msg.step < row_bytes)
    throw FrameError("step " + std::to_string(msg.step) + " is smaller than a row of " +
                     size_text(msg.width, msg.height) + " " + msg.encoding + " (" +
                     std::to_string(row_bytes) + " bytes)");
  if (msg.step % CV_ELEM_SIZE1(type) != 0)
    throw FrameError("step " + std::to_string(msg.step) + " is not a multiple of the " +
                     std::to_string(CV_ELEM_SIZE1(type)) + "-byte sample of " + msg.encoding);
  const size_t expected = static_cast<size_t>(msg.step) * msg.height;
  if (msg.data.size() != expected)
    throw FrameError("data holds " + std::to_string(msg.data.size()) + " bytes, but step " +
                     std::to_string(msg.step) + " x height " + std::to_string(msg.height) + " = " +
                     std::to_string(expected));
  // Checked before any conversion, so a bad crop costs nothing.
  if (limits.crop_top_rows + limits.crop_bottom_rows >= static_cast<int64_t>(msg.height))
    throw FrameError("cropping " + std::to_string(limits.crop_top_rows) + " top and " +
                     std::to_string(limits.crop_bottom_rows) + " bottom rows leaves nothing of a " +
                     std::to_string(msg.height) + "-row image");

  // cv::Mat has no const view; the detector only reads.
  const cv::Mat view(static_cast<int>(msg.height), static_cast<int>(msg.width), type,
                     const_cast<uint8_t*>(msg.data.data()), msg.step);
  if (msg.encoding == enc::RGB8) {
    cv::cvtColor(view, scratch, cv::COLOR_RGB2BGR);
    return scratch;
  }
  const bool swap = pixel_bytes == 2 && (msg.is_bigendian != 0) != host_is_big_endian();
  if (swap) {
    // Read each sample in the message's byte order; the result is in the host's.
    const bool big = msg.is_bigendian != 0;
    scratch.create(view.rows, view.cols, CV_16UC1);
    for (int r = 0; r < view.rows; ++r) {
      const uint8_t* src = view.ptr<uint8_t>(r);
      uint16_t* dst = scratch.ptr<uint16_t>(r);
      for (int c = 0; c < view.cols; ++c) {
        const uint16_t b0 = src[2 * c], b1 = src[2 * c + 1];
        dst[c] = static_cast<uint16_t>(big ? (b0 << 8) | b1 : (b1 << 8) | b0);
      }
    }
    return scratch;
  }
  return view;
}

cv::Mat crop_telemetry(const cv::Mat& full, const FrameLimits& limits) {
  if (limits.crop_top_rows == 0 && limits.crop_bottom_rows == 0) return full;
  const int rows = full.rows - limits.crop_top_rows - limits.crop_bottom_rows;
  if (rows <= 0)
    throw FrameError("cropping " + std::to_string(limits.crop_top_rows) + " top and " +
                     std::to_string(limits.crop_bottom_rows) + " bottom rows leaves nothing of a " +
                     std::to_string(full.rows) + "-row image");
  return full.rowRange(limits.crop_top_rows, limits.crop_top_rows + rows);
}

void display_bgr(const cv::Mat& frame, double low_percent, double high_percent, cv::Mat& out) {
  if (frame.type() == CV_8UC3) {
    frame.copyTo(out);
    return;
  }
  if (frame.type() == CV_8UC1) {
    cv::cvtColor(frame, out, cv::COLOR_GRAY2BGR);
    return;
  }
  // 16-bit: black and white levels from a full histogram, as in jfd3::Preprocessor.
  std::vector<uint32_t> histogram(65536, 0);
  for (int r = 0; r < frame.rows; ++r) {
    const uint16_t* row = frame.ptr<uint16_t>(r);
    for (int c = 0; c < frame.cols; ++c) ++histogram[row[c]];
  }
  const double n = static_cast<double>(frame.total());
  auto level = [&](double percent) {
    const double rank = std::max(1.0, std::ceil(percent / 100.0 * n));
    double seen = 0;
    for (int v = 0; v < 65536; ++v) {
      seen += histogram[v];
      if (seen >= rank) return v;
    }
    return 65535;
  };
  const int lo = level(low_percent), hi = std::max(level(high_percent), lo + 1);
  cv::Mat grey;
  frame.convertTo(grey, CV_8UC1, 255.0 / (hi - lo), -255.0 * lo / (hi - lo));
  cv::cvtColor(grey, out, cv::COLOR_GRAY2BGR);
}

}  // namespace jfd3_ros
