// Frame -> model input: each accepted pixel format, the 16-bit stretch, the size policies and
// the refusal of frames the detector cannot use.
#include <gtest/gtest.h>

#include <opencv2/core.hpp>

#include "jfd3/error.h"
#include "jfd3/preprocess.h"

namespace {

using namespace jfd3;

TEST(Preprocess, Grey8IsScaledAndReplicated) {
  cv::Mat frame(64, 96, CV_8UC1);
  for (int r = 0; r < 64; ++r)
    for (int c = 0; c < 96; ++c) frame.at<uint8_t>(r, c) = static_cast<uint8_t>((r * 7 + c) % 256);
  Preprocessor pre;
  Tensor x;
  const InputMapping map = pre.run(frame, x);
  ASSERT_EQ(x.shape(), (Shape{3, 64, 96}));
  EXPECT_EQ(map.scale_x, 1.0);
  for (int ch = 0; ch < 3; ++ch) {
    EXPECT_FLOAT_EQ(x[(ch * 64 + 5) * 96 + 9], ((5 * 7 + 9) % 256) / 255.0f);
  }
}

TEST(Preprocess, BgrBecomesRgb) {
  cv::Mat frame(32, 32, CV_8UC3, cv::Scalar(10, 20, 30));  // B, G, R
  Preprocessor pre;
  Tensor x;
  pre.run(frame, x);
  EXPECT_FLOAT_EQ(x[0], 30 / 255.0f);            // R plane
  EXPECT_FLOAT_EQ(x[32 * 32], 20 / 255.0f);      // G plane
  EXPECT_FLOAT_EQ(x[2 * 32 * 32], 10 / 255.0f);  // B plane
}

TEST(Preprocess, Grey16IsPercentileStretched) {
  // 1000 pixels 1000..1999 in a 32x32 frame (24 more at 1999): 1 % -> ~1010, 99.9 % -> 1999.
  cv::Mat frame(32, 32, CV_16UC1);
  for (int i = 0; i < 1024; ++i)
    frame.at<uint16_t>(i / 32, i % 32) = static_cast<uint16_t>(1000 + std::min(i, 999));
  PreprocessOptions o;
  o.stretch_low_percent = 1.0;
  o.stretch_high_percent = 99.9;
  Preprocessor pre(o);
  Tensor x;
  pre.run(frame, x);
  // Nearest rank: k_lo = round(0.01 * 1023) = 10 -> value 1010; k_hi = round(0.999 * 1023) = 1022.
  EXPECT_FLOAT_EQ(x[0], 0.0f);   // 1000 is below the low percentile: clipped
  EXPECT_FLOAT_EQ(x[10], 0.0f);  // 1010 is black
  EXPECT_NEAR(x[500], (1500 - 1010) / 989.0f, 1e-6f);
  EXPECT_FLOAT_EQ(x[1023], 1.0f);
}

TEST(Preprocess, SaturatedAndFlat16BitFramesAreFinite) {
  for (uint16_t v : {uint16_t{0}, uint16_t{65535}}) {
    cv::Mat frame(32, 64, CV_16UC1, cv::Scalar(v));
    Preprocessor pre;
    Tensor x;
    pre.run(frame, x);
    for (int64_t i = 0; i < x.numel(); ++i) ASSERT_TRUE(std::isfinite(x[i]));
  }
}

TEST(Preprocess, SizesThatAreNotMultiplesOf32) {
  cv::Mat frame(256, 300, CV_8UC1, cv::Scalar(128));
  Tensor x;
  Preprocessor stretch;
  InputMapping m = stretch.run(frame, x);
  EXPECT_EQ(x.shape(), (Shape{3, 256, 288}));
  EXPECT_DOUBLE_EQ(m.scale_x, 300.0 / 288.0);
  EXPECT_DOUBLE_EQ(m.scale_y, 1.0);

  PreprocessOptions o;
  o.resize = ResizePolicy::kLetterbox;
  o.input_h = 320;
  o.input_w = 320;
  Preprocessor letterbox(o);
  m = letterbox.run(frame, x);
  EXPECT_EQ(x.shape(), (Shape{3, 320, 320}));
  // 300 -> 320 wide (scale 16/15), 256 -> 273 high; the margin below is black.
  EXPECT_NEAR(m.scale_x, 300.0 / 320.0, 1e-9);
  EXPECT_NEAR(m.scale_y, 256.0 / 273.0, 1e-9);
  EXPECT_NEAR(x[10 * 320 + 10], 128 / 255.0f, 1e-5f);
  EXPECT_EQ(x[300 * 320 + 10], 0.0f);
}

TEST(Preprocess, RefusesUnusableFrames) {
  Preprocessor pre;
  Tensor x;
  EXPECT_THROW(pre.run(cv::Mat(), x), Error);
  EXPECT_THROW(pre.run(cv::Mat(32, 32, CV_16UC3, cv::Scalar(0)), x), Error);
  EXPECT_THROW(pre.run(cv::Mat(32, 32, CV_8UC4, cv::Scalar(0)), x), Error);
  EXPECT_THROW(pre.run(cv::Mat(32, 32, CV_64FC1, cv::Scalar(0)), x), Error);
  cv::Mat nan(32, 32, CV_32FC1, cv::Scalar(20.0f));
  nan.at<float>(3, 4) = std::numeric_limits<float>::quiet_NaN();
  try {
    pre.run(nan, x);
    FAIL() << "NaN accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("NaN"), std::string::npos) << e.what();
  }
  cv::Mat inf(32, 32, CV_32FC1, cv::Scalar(20.0f));
  inf.at<float>(0, 0) = std::numeric_limits<float>::infinity();
  EXPECT_THROW(pre.run(inf, x), Error);
  PreprocessOptions small;
  small.max_pixels = 1000;
  Preprocessor limited(small);
  EXPECT_THROW(limited.run(cv::Mat(64, 64, CV_8UC1, cv::Scalar(0)), x), Error);
  // The preprocessor stays usable after a refusal.
  EXPECT_NO_THROW(pre.run(cv::Mat(32, 32, CV_8UC1, cv::Scalar(7)), x));
}

}  // namespace
