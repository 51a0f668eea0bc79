// sensor_msgs/Image -> cv::Mat (include/jfd3_ros/frame_conversion.h): every accepted encoding,
// byte order, and each refusal, without a ROS master.
#include <cstring>

#include <gtest/gtest.h>

#include "jfd3_ros/frame_conversion.h"

namespace {

using jfd3_ros::FrameError;
using jfd3_ros::FrameLimits;
using jfd3_ros::image_to_mat;

sensor_msgs::Image make_image(const std::string& encoding, int w, int h, int bytes_per_pixel,
                              int padding = 0) {
  sensor_msgs::Image img;
  img.encoding = encoding;
  img.width = w;
  img.height = h;
  img.step = w * bytes_per_pixel + padding;
  img.data.resize(static_cast<size_t>(img.step) * h);
  for (size_t i = 0; i < img.data.size(); ++i) img.data[i] = static_cast<uint8_t>(i * 7 + 3);
  return img;
}

std::string refusal(const sensor_msgs::Image& img, const FrameLimits& limits = {}) {
  cv::Mat scratch;
  try {
    image_to_mat(img, limits, scratch);
  } catch (const FrameError& e) {
    return e.what();
  }
  return "";
}

TEST(FrameConversion, Mono8IsAViewWithTheMessageStep) {
  const sensor_msgs::Image img = make_image("mono8", 5, 3, 1, /*padding=*/3);
  cv::Mat scratch;
  const cv::Mat m = image_to_mat(img, {}, scratch);
  EXPECT_EQ(m.type(), CV_8UC1);
  EXPECT_EQ(m.data, img.data.data());  // no copy
  EXPECT_EQ(m.step[0], 8u);
  EXPECT_EQ(m.at<uint8_t>(2, 4), img.data[2 * 8 + 4]);
}

TEST(FrameConversion, Mono16And16UC1AreViewsInHostOrder) {
  for (const char* enc : {"mono16", "16UC1"}) {
    const sensor_msgs::Image img = make_image(enc, 4, 2, 2);
    cv::Mat scratch;
    const cv::Mat m = image_to_mat(img, {}, scratch);
    EXPECT_EQ(m.type(), CV_16UC1) << enc;
    EXPECT_EQ(m.data, img.data.data()) << enc;
    uint16_t want;
    std::memcpy(&want, &img.data[(1 * 4 + 3) * 2], 2);
    EXPECT_EQ(m.at<uint16_t>(1, 3), want) << enc;
  }
}

TEST(FrameConversion, BigEndian16BitIsSwapped) {
  sensor_msgs::Image img = make_image("mono16", 3, 2, 2);
  img.is_bigendian = 1;
  // Sample (1, 2) = 0x1234 written most significant byte first.
  img.data[(1 * 3 + 2) * 2] = 0x12;
  img.data[(1 * 3 + 2) * 2 + 1] = 0x34;
  cv::Mat scratch;
  const cv::Mat m = image_to_mat(img, {}, scratch);
  EXPECT_EQ(m.type(), CV_16UC1);
  EXPECT_EQ(m.at<uint16_t>(1, 2), 0x1234);
  EXPECT_NE(m.data, img.data.data());
}

TEST(FrameConversion, Rgb8BecomesBgr) {
  sensor_msgs::Image img = make_image("rgb8", 2, 1, 3);
  img.data = {10, 20, 30, 40, 50, 60};
  cv::Mat scratch;
  const cv::Mat m = image_to_mat(img, {}, scratch);
  ASSERT_EQ(m.type(), CV_8UC3);
  EXPECT_EQ(m.at<cv::Vec3b>(0, 0), cv::Vec3b(30, 20, 10));
  EXPECT_EQ(m.at<cv::Vec3b>(0, 1), cv::Vec3b(60, 50, 40));
  img.encoding = "bgr8";
  const cv::Mat b = image_to_mat(img, {}, scratch);
  EXPECT_EQ(b.at<cv::Vec3b>(0, 0), cv::Vec3b(10, 20, 30));
  EXPECT_EQ(b.data, img.data.data());
}

TEST(FrameConversion, RefusesWhatIsNotAFrame) {
  EXPECT_NE(refusal(make_image("yuv422", 4, 4, 2)).find("unsupported encoding 'yuv422'"),
            std::string::npos);
  EXPECT_NE(refusal(make_image("32FC1", 4, 4, 4)).find("unsupported encoding"), std::string::npos);
  EXPECT_NE(refusal(make_image("mono8", 0, 4, 1)).find("empty image"), std::string::npos);
  EXPECT_NE(refusal(make_image("mono8", 4, 0, 1)).find("empty image"), std::string::npos);

  sensor_msgs::Image short_step = make_image("mono16", 8, 2, 2);
  short_step.step = 15;
  EXPECT_NE(refusal(short_step).find("smaller than a row"), std::string::npos);
  sensor_msgs::Image odd_step = make_image("mono16", 8, 2, 2, /*padding=*/1);
  EXPECT_NE(refusal(odd_step).find("not a multiple"), std::string::npos);
  sensor_msgs::Image truncated = make_image("bgr8", 8, 4, 3);
  truncated.data.resize(truncated.data.size() - 1);
  EXPECT_NE(refusal(truncated).find("data holds"), std::string::npos);

  FrameLimits small;
  small.max_pixels = 100;
  EXPECT_NE(refusal(make_image("mono8", 11, 10, 1), small).find("max_pixels"), std::string::npos);
  EXPECT_EQ(refusal(make_image("mono8", 10, 10, 1), small), "");

  FrameLimits crop;
  crop.crop_top_rows = 3;
  crop.crop_bottom_rows = 1;
  EXPECT_NE(refusal(make_image("mono8", 10, 4, 1), crop).find("leaves nothing"), std::string::npos);
  EXPECT_EQ(refusal(make_image("mono8", 10, 5, 1), crop), "");
}

TEST(FrameConversion, CropRemovesTelemetryRows) {
  const sensor_msgs::Image img = make_image("mono8", 6, 10, 1);
  FrameLimits limits;
  limits.crop_top_rows = 2;
  limits.crop_bottom_rows = 1;
  cv::Mat scratch;
  const cv::Mat full = image_to_mat(img, limits, scratch);
  const cv::Mat roi = jfd3_ros::crop_telemetry(full, limits);
  EXPECT_EQ(roi.rows, 7);
  EXPECT_EQ(roi.cols, 6);
  EXPECT_EQ(roi.at<uint8_t>(0, 0), full.at<uint8_t>(2, 0));
  EXPECT_EQ(roi.data, full.data + 2 * full.step[0]);  // a view
}

TEST(FrameConversion, DisplayStretchesSixteenBit) {
  cv::Mat frame(4, 25, CV_16UC1);
  for (int i = 0; i < 100; ++i)
    frame.at<uint16_t>(i / 25, i % 25) = static_cast<uint16_t>(1000 + 10 * i);
  cv::Mat out;
  jfd3_ros::display_bgr(frame, 1.0, 99.0, out);
  ASSERT_EQ(out.type(), CV_8UC3);
  EXPECT_EQ(out.at<cv::Vec3b>(0, 0)[0], 0);     // the lowest 1 % is black
  EXPECT_EQ(out.at<cv::Vec3b>(3, 24)[0], 255);  // the top 1 % is white
  const int mid = out.at<cv::Vec3b>(2, 0)[0];   // sample 50: half way
  EXPECT_NEAR(mid, 128, 4);
  cv::Mat grey(2, 2, CV_8UC1, cv::Scalar(77));
  jfd3_ros::display_bgr(grey, 1.0, 99.0, out);
  EXPECT_EQ(out.at<cv::Vec3b>(1, 1), cv::Vec3b(77, 77, 77));
}

}  // namespace
