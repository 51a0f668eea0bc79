// The detector nodelet's parameters: defaults, ranges, and the checks both the start-up
// parameters and dynamic_reconfigure go through (config/detector.yaml documents each one;
// cfg/Detector.cfg lists the runtime-tunable subset).
//
// validate() is the one place a range lives: the nodelet refuses a value outside it (at start
// the parameter falls back to its default; at runtime the old value stays) and logs the message
// validate() returns. No ROS here, so the checks have a plain gtest.
#pragma once

#include <string>
#include <vector>

#include "jfd3/detector.h"

namespace jfd3_ros {

struct DetectorParams {
  // Model and engine
  std::string model;                          // path to a jfd3 .safetensors file (required)
  int threads = 0;                            // [0, 256]; 0 = all hardware threads
  std::string precision = "fp32";             // fp32 | bf16 (AVX512-BF16 CPUs)
  double score_threshold = 0.3;               // [0, 1]; suits the shipped model (runtime)
  int max_detections = 100;                   // [1, 300]                      (runtime)
  double nms_iou = 0.5;                       // [0, 1); 0 = no NMS            (runtime)
  double stretch_low_percent = 1.0;           // [0, 100), < high              (runtime)
  double stretch_high_percent = 99.9;         // (0, 100], > low               (runtime)
  std::string input_size_policy = "stretch";  // stretch | letterbox | native
  int input_width = 0;           // fixed model input; 0 = from the frame; multiple of 32
  int input_height = 0;          //   (both 0 or both set), at most 4096
  int max_pixels = 4096 * 4096;  // [1, 2^28]; larger frames are refused

  // Input
  int crop_top_rows = 0;     // [0, 64] telemetry rows removed before detection
  int crop_bottom_rows = 0;  // [0, 64]
  bool lazy = false;         // subscribe to the image only while an output is used

  // Bearings
  std::string target_frame;  // empty = the camera's optical frame
  double tf_timeout = 0.05;  // [0, 1] s to wait for the transform at the image stamp

  // Outputs
  bool publish_detection_image = true;  //                               (runtime)
  bool publish_markers = true;          //                               (runtime)
  double marker_lifetime = 0.5;         // [0.01, 60] s
  double marker_length = 10.0;          // (0, 10000] m, length of the bearing arrows

  // Diagnostics
  int stats_window = 100;        // [10, 10000] frames for p50 / p95 / max
  double expected_rate = 0.0;    // [0, 1000] Hz; 0 = no rate expectation
  double max_stamp_delay = 1.0;  // (0, 3600] s; stamp-to-publish above is a warning
};

// Checks every field. For each one out of range, appends "name = value is out of range ...;
// using default" and resets the field to DetectorParams{}'s value. Returns the messages (empty
// when everything was valid).
std::vector<std::string> validate(DetectorParams& p);

// The runtime-tunable fields of `candidate` checked against the ranges above, without changing
// anything. Returns the problems (empty when the values may be applied).
std::vector<std::string> check_runtime(const DetectorParams& candidate);

// "name = value" lines, one per parameter, for the start-up log.
std::string describe(const DetectorParams& p);

// The engine's options for these parameters.
jfd3::DetectorOptions to_detector_options(const DetectorParams& p);
jfd3::PreprocessOptions to_preprocess_options(const DetectorParams& p);

}  // namespace jfd3_ros
