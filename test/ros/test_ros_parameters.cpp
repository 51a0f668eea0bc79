// Parameter ranges (include/jfd3_ros/parameters.h), the checks both the start-up parameters and
// dynamic_reconfigure go through, and their mapping to the engine's options.
#include <gtest/gtest.h>

#include "jfd3_ros/parameters.h"

namespace {

using jfd3_ros::DetectorParams;

bool mentions(const std::vector<std::string>& problems, const std::string& what) {
  for (const auto& p : problems)
    if (p.find(what) != std::string::npos) return true;
  return false;
}

TEST(Parameters, DefaultsAreValid) {
  DetectorParams p;
  EXPECT_TRUE(jfd3_ros::validate(p).empty());
  EXPECT_TRUE(jfd3_ros::check_runtime(p).empty());
}

TEST(Parameters, OutOfRangeFallsBackToTheDefault) {
  DetectorParams p;
  p.threads = -1;
  p.score_threshold = 1.5;
  p.max_detections = 0;
  p.tf_timeout = 5;
  p.crop_top_rows = 100;
  p.input_size_policy = "squash";
  p.nms_iou = 1.0;  // IoU never exceeds 1: off would be 0, so 1 is refused
  const auto problems = jfd3_ros::validate(p);
  EXPECT_EQ(problems.size(), 7u);
  EXPECT_TRUE(mentions(problems, "nms_iou = 1 is out of range [0, 1); using 0.5"));
  EXPECT_TRUE(mentions(problems, "threads = -1 is out of range [0, 256]; using 0"));
  EXPECT_TRUE(mentions(problems, "score_threshold = 1.5 is out of range [0, 1]; using 0.3"));
  EXPECT_TRUE(mentions(problems, "input_size_policy = 'squash'"));
  const DetectorParams d;
  EXPECT_EQ(p.threads, d.threads);
  EXPECT_EQ(p.score_threshold, d.score_threshold);
  EXPECT_EQ(p.max_detections, d.max_detections);
  EXPECT_EQ(p.nms_iou, d.nms_iou);
  EXPECT_EQ(p.tf_timeout, d.tf_timeout);
  EXPECT_EQ(p.crop_top_rows, 0);
  EXPECT_EQ(p.input_size_policy, "stretch");
}

TEST(Parameters, PrecisionIsFp32OrASupportedBf16) {
  DetectorParams p;
  p.precision = "int8";
  EXPECT_TRUE(mentions(jfd3_ros::validate(p), "precision = 'int8' is not one of fp32, bf16"));
  EXPECT_EQ(p.precision, "fp32");
  p.precision = "bf16";
  const auto problems = jfd3_ros::validate(p);
  if (jfd3::precision_supported(jfd3::Precision::kBfloat16)) {
    EXPECT_TRUE(problems.empty());
    EXPECT_EQ(p.precision, "bf16");
    EXPECT_EQ(jfd3_ros::to_detector_options(p).precision, jfd3::Precision::kBfloat16);
  } else {  // refused with the reason, fp32 in force
    EXPECT_TRUE(mentions(problems, "needs a CPU with AVX512-BF16"));
    EXPECT_EQ(p.precision, "fp32");
  }
  EXPECT_NE(jfd3_ros::describe(p).find("precision = "), std::string::npos);
}

TEST(Parameters, StretchLowMustBeBelowHigh) {
  DetectorParams p;
  p.stretch_low_percent = 60;
  p.stretch_high_percent = 40;
  EXPECT_TRUE(mentions(jfd3_ros::check_runtime(p), "must be below"));
  EXPECT_TRUE(mentions(jfd3_ros::validate(p), "must be below"));
  EXPECT_EQ(p.stretch_low_percent, 1.0);
  EXPECT_EQ(p.stretch_high_percent, 99.9);
  p.stretch_high_percent = 100;  // the closed end
  p.stretch_low_percent = 0;
  EXPECT_TRUE(jfd3_ros::validate(p).empty());
  p.stretch_low_percent = 100;  // the open end
  EXPECT_TRUE(
      mentions(jfd3_ros::validate(p), "stretch_low_percent = 100 is out of range [0, 100)"));
}

TEST(Parameters, FixedInputSizeIsBothOrNeitherAndMultiplesOf32) {
  DetectorParams p;
  p.input_width = 640;
  p.input_height = 0;
  EXPECT_TRUE(mentions(jfd3_ros::validate(p), "multiples of 32"));
  EXPECT_EQ(p.input_width, 0);
  p.input_width = 640;
  p.input_height = 500;
  EXPECT_TRUE(mentions(jfd3_ros::validate(p), "multiples of 32"));
  p.input_width = 640;
  p.input_height = 512;
  EXPECT_TRUE(jfd3_ros::validate(p).empty());
  EXPECT_EQ(p.input_height, 512);
}

TEST(Parameters, RuntimeCheckChangesNothing) {
  DetectorParams p;
  p.score_threshold = -0.1;
  const auto problems = jfd3_ros::check_runtime(p);
  EXPECT_TRUE(mentions(problems, "score_threshold"));
  EXPECT_EQ(p.score_threshold, -0.1);
}

TEST(Parameters, EngineOptionsCarryTheValues) {
  DetectorParams p;
  p.model = "m.safetensors";
  p.threads = 3;
  p.score_threshold = 0.25;
  p.max_detections = 7;
  p.nms_iou = 0.6;
  p.stretch_low_percent = 2;
  p.stretch_high_percent = 98;
  p.input_size_policy = "letterbox";
  p.input_width = 320;
  p.input_height = 256;
  p.max_pixels = 12345;
  const jfd3::DetectorOptions o = jfd3_ros::to_detector_options(p);
  EXPECT_EQ(o.model_path, "m.safetensors");
  EXPECT_EQ(o.threads, 3);
  EXPECT_FLOAT_EQ(o.score_threshold, 0.25f);
  EXPECT_EQ(o.max_detections, 7);
  EXPECT_FLOAT_EQ(o.nms_iou, 0.6f);
  EXPECT_EQ(o.preprocess.stretch_low_percent, 2);
  EXPECT_EQ(o.preprocess.stretch_high_percent, 98);
  EXPECT_EQ(o.preprocess.resize, jfd3::ResizePolicy::kLetterbox);
  EXPECT_EQ(o.preprocess.input_w, 320);
  EXPECT_EQ(o.preprocess.input_h, 256);
  EXPECT_EQ(o.preprocess.max_pixels, 12345);
  EXPECT_NE(jfd3_ros::describe(p).find("input_size_policy = letterbox"), std::string::npos);
}

}  // namespace
