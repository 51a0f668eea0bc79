// libFuzzer target: the nodelet's frame path without ROS (src/ros/frame_conversion.cpp, then
// the engine's preprocessing): a sensor_msgs/Image with an arbitrary encoding string, width,
// height, step, is_bigendian and data goes through jfd3_ros::image_to_mat, crop_telemetry and
// display_bgr, and what they accept through jfd3::Preprocessor::run, as
// DetectorNodelet::process does before the detector.
// The message type comes from Debian's ROS headers (/usr/include/sensor_msgs); no master.
// Limits are drawn from the ranges the nodelet's parameters accept (src/ros/parameters.cpp:
// max_pixels 1..2^28, crop rows 0..64, display percentiles 0 <= low < high <= 100).
// Refusals: jfd3_ros::FrameError (conversion), jfd3::Error (preprocessing). On success the
// result must have the message's size and one of the documented types.
#include <fuzzer/FuzzedDataProvider.h>

#include <string>
#include <vector>

#include <sensor_msgs/Image.h>
#include <opencv2/core.hpp>

#include "fuzz_common.h"
#include "jfd3/error.h"
#include "jfd3/preprocess.h"
#include "jfd3/tensor.h"
#include "jfd3_ros/frame_conversion.h"

namespace {

std::string make_encoding(FuzzedDataProvider& in) {
  static const char* const kKnown[] = {"mono8", "mono16", "16UC1", "bgr8",  "rgb8",        "bgra8",
                                       "rgba8", "32FC1",  "8UC1",  "16SC1", "bayer_rggb8", "yuv422",
                                       "MONO8", "mono8 ", "",      "8UC3"};
  const int pick = in.ConsumeIntegralInRange<int>(0, 19);
  if (pick < 16) return kKnown[pick];
  return in.ConsumeRandomLengthString(24);
}

uint32_t pixel_bytes(const std::string& encoding) {
  if (encoding == "mono16" || encoding == "16UC1") return 2;
  if (encoding == "bgr8" || encoding == "rgb8") return 3;
  return 1;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  FuzzedDataProvider in(data, size);
  sensor_msgs::Image msg;
  msg.encoding = make_encoding(in);
  // Mostly small consistent images; sometimes any 32-bit size, step and length.
  const bool wild = in.ConsumeIntegralInRange<int>(0, 5) == 0;
  msg.width = wild ? in.ConsumeIntegral<uint32_t>() : in.ConsumeIntegralInRange<uint32_t>(0, 96);
  msg.height = wild ? in.ConsumeIntegral<uint32_t>() : in.ConsumeIntegralInRange<uint32_t>(0, 96);
  const uint32_t pad = in.ConsumeIntegralInRange<uint32_t>(0, 9);
  msg.step = wild ? in.ConsumeIntegral<uint32_t>()
                  : static_cast<uint32_t>(msg.width * pixel_bytes(msg.encoding) + pad);
  msg.is_bigendian = in.ConsumeIntegral<uint8_t>();
  jfd3_ros::FrameLimits limits;
  if (in.ConsumeBool()) limits.max_pixels = in.ConsumeIntegralInRange<int64_t>(1, 1 << 28);
  limits.crop_top_rows = in.ConsumeIntegralInRange<int>(0, 64) * in.ConsumeBool();
  limits.crop_bottom_rows = in.ConsumeIntegralInRange<int>(0, 64) * in.ConsumeBool();
  const double low = in.ConsumeFloatingPointInRange<double>(0.0, 99.0);
  const double high = in.ConsumeFloatingPointInRange<double>(low, 100.0);
  const bool exact_length = in.ConsumeIntegralInRange<int>(0, 7) != 0;
  std::vector<uint8_t> bytes = in.ConsumeRemainingBytes<uint8_t>();
  const uint64_t expected = uint64_t{msg.step} * msg.height;
  if (exact_length && expected <= (1u << 16)) {
    msg.data.resize(expected);
    for (size_t i = 0; i < msg.data.size(); ++i) {
      msg.data[i] = bytes.empty() ? static_cast<uint8_t>(i) : bytes[i % bytes.size()];
    }
  } else {
    msg.data = std::move(bytes);
  }

  cv::Mat scratch, roi;
  try {
    const cv::Mat full = jfd3_ros::image_to_mat(msg, limits, scratch);
    FUZZ_CHECK(full.rows == static_cast<int>(msg.height) &&
               full.cols == static_cast<int>(msg.width));
    FUZZ_CHECK(full.type() == CV_8UC1 || full.type() == CV_16UC1 || full.type() == CV_8UC3);
    roi = jfd3_ros::crop_telemetry(full, limits);
    FUZZ_CHECK(roi.rows == full.rows - limits.crop_top_rows - limits.crop_bottom_rows);
    cv::Mat picture;
    jfd3_ros::display_bgr(roi, low, high, picture);
    FUZZ_CHECK(picture.type() == CV_8UC3 && picture.size() == roi.size());
  } catch (const jfd3_ros::FrameError&) {
    return 0;
  }
  jfd3::PreprocessOptions options;
  options.max_pixels = limits.max_pixels;
  jfd3::Preprocessor pre(options);
  jfd3::Tensor input;
  try {
    pre.run(roi, input);
  } catch (const jfd3::Error&) {
  }
  return 0;
}
