// sensor_msgs/Image -> the cv::Mat jfd3::Detector accepts, with every check a corrupt or unusual
// message needs (ros_conventions.md §1 "16-bit thermal handling").
//
// Accepted encodings and what they become:
//   mono8          CV_8UC1, a view of the message's bytes
//   mono16, 16UC1  CV_16UC1, a view (read as passthrough: cv_bridge refuses 16UC1 -> mono16);
//                  big-endian data (is_bigendian on a little-endian host) is byte-swapped into
//                  the scratch buffer
//   bgr8           CV_8UC3, a view
//   rgb8           CV_8UC3 BGR, converted into the scratch buffer
// Anything else is refused, as are empty images, images over max_pixels, a step smaller than a
// row or not a multiple of the pixel size, a data size other than step * height, and a crop
// that leaves no rows. A refusal is a FrameError whose message names the problem and what was
// expected; the caller logs it and drops the frame.
//
// No ROS master is involved (only the message type), so this has its own gtest.
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>

#include <sensor_msgs/Image.h>
#include <opencv2/core.hpp>

namespace jfd3_ros {

class FrameError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

struct FrameLimits {
  int64_t max_pixels = 4096 * 4096;  // width * height above this is refused
  int crop_top_rows = 0;             // telemetry rows removed before detection
  int crop_bottom_rows = 0;
};

// Is `encoding` one of the accepted encodings?
bool supported_encoding(const std::string& encoding);

// The whole received image as a cv::Mat of a type the detector accepts. The result views
// msg.data when no conversion is needed, so `msg` must outlive it; otherwise it lives in
// `scratch`, which is reused between calls (no allocation once the size repeats).
// Throws FrameError.
cv::Mat image_to_mat(const sensor_msgs::Image& msg, const FrameLimits& limits, cv::Mat& scratch);

// The rows the detector sees: the image less the telemetry rows (a view of `full`). Detection
// boxes found in it are shifted down by limits.crop_top_rows to get back to `full`'s pixels.
// Throws FrameError when the crop leaves no rows.
cv::Mat crop_telemetry(const cv::Mat& full, const FrameLimits& limits);

// A bgr8 picture of a detector frame for the detection image: 8-bit frames as they are, 16-bit
// frames after a percentile stretch (the same nearest-rank percentiles the detector uses, so
// the picture shows what the detector saw; never cv_bridge's fixed 255/65535 scaling). Writes
// `out` (reused between calls).
void display_bgr(const cv::Mat& frame, double low_percent, double high_percent, cv::Mat& out);

}  // namespace jfd3_ros
