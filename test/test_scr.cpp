// Signal-to-clutter ratio on hand-computed arrays, and the .npy feature-map reader.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <fstream>
#include <string>

#include <unistd.h>

#include "jfd3/data/scr.h"
#include "jfd3/error.h"

namespace {

using jfd3::data::ScrResult;
using jfd3::data::signal_to_clutter;

// 6x6: target pixels (rows 2-3, cols 2-3) = 100; the one-pixel ring around them (rows 1-4,
// cols 1-4, 12 pixels) alternates 10, 20 (6 each); everything further out is 255.
// mu_t = 100, mu_b = 15, sigma_b = 5 (population) -> SCR = 85 / 5 = 17.
template <typename T>
cv::Mat ring_image(int type) {
  cv::Mat img(6, 6, type, cv::Scalar::all(255));
  int n = 0;
  for (int r = 1; r <= 4; ++r) {
    for (int c = 1; c <= 4; ++c) {
      const bool target = r >= 2 && r <= 3 && c >= 2 && c <= 3;
      img.at<T>(r, c) = static_cast<T>(target ? 100 : (n++ % 2 ? 20 : 10));
    }
  }
  return img;
}

TEST(Scr, HandComputedRing) {
  const ScrResult s = signal_to_clutter(ring_image<uint8_t>(CV_8U), 2, 2, 2, 2, 1);
  EXPECT_TRUE(s.valid);
  EXPECT_EQ(s.target_pixels, 4);
  EXPECT_EQ(s.background_pixels, 12);
  EXPECT_DOUBLE_EQ(s.mu_target, 100.0);
  EXPECT_DOUBLE_EQ(s.mu_background, 15.0);
  EXPECT_DOUBLE_EQ(s.sigma_background, 5.0);
  EXPECT_DOUBLE_EQ(s.scr, 17.0);
}

TEST(Scr, AnyDepthAndFloatMaps) {
  EXPECT_DOUBLE_EQ(signal_to_clutter(ring_image<uint16_t>(CV_16U), 2, 2, 2, 2, 1).scr, 17.0);
  EXPECT_DOUBLE_EQ(signal_to_clutter(ring_image<float>(CV_32F), 2, 2, 2, 2, 1).scr, 17.0);
  EXPECT_DOUBLE_EQ(signal_to_clutter(ring_image<double>(CV_64F), 2, 2, 2, 2, 1).scr, 17.0);
  // Three equal channels: their mean is the same picture.
  cv::Mat grey = ring_image<uint8_t>(CV_8U), colour;
  cv::Mat planes[] = {grey, grey, grey};
  cv::merge(planes, 3, colour);
  EXPECT_DOUBLE_EQ(signal_to_clutter(colour, 2, 2, 2, 2, 1).scr, 17.0);
  // A dark target on a bright ring: the absolute difference.
  cv::Mat inverted = 255 - grey;
  EXPECT_DOUBLE_EQ(signal_to_clutter(inverted, 2, 2, 2, 2, 1).scr, 17.0);
}

TEST(Scr, PixelCentresDecideMembership) {
  // Box [1.6, 4.4): the centres 2.5 and 3.5 are in it, 1.5 and 4.5 are not -> the same pixels.
  // Margin 1: [0.6, 5.4) takes the centres 1.5 .. 4.5 -> the same ring.
  const ScrResult s = signal_to_clutter(ring_image<uint8_t>(CV_8U), 1.6, 1.6, 2.8, 2.8, 1);
  EXPECT_EQ(s.target_pixels, 4);
  EXPECT_EQ(s.background_pixels, 12);
  EXPECT_DOUBLE_EQ(s.scr, 17.0);
}

TEST(Scr, RingIsClippedToTheImage) {
  // Target = the top-left pixel (value 9); margin 1 -> ring = (0,1), (1,0), (1,1) = 1, 2, 3.
  cv::Mat img(4, 4, CV_8U, cv::Scalar(200));
  img.at<uint8_t>(0, 0) = 9;
  img.at<uint8_t>(0, 1) = 1;
  img.at<uint8_t>(1, 0) = 2;
  img.at<uint8_t>(1, 1) = 3;
  const ScrResult s = signal_to_clutter(img, 0, 0, 1, 1, 1);
  EXPECT_EQ(s.background_pixels, 3);
  EXPECT_DOUBLE_EQ(s.mu_background, 2.0);
  EXPECT_DOUBLE_EQ(s.sigma_background, std::sqrt(2.0 / 3.0));
  EXPECT_DOUBLE_EQ(s.scr, 7.0 / std::sqrt(2.0 / 3.0));
}

TEST(Scr, UndefinedCases) {
  cv::Mat flat(10, 10, CV_8U, cv::Scalar(50));
  flat.at<uint8_t>(5, 5) = 90;
  const ScrResult s = signal_to_clutter(flat, 5, 5, 1, 1, 2);
  EXPECT_FALSE(s.valid);  // sigma_b = 0
  EXPECT_TRUE(std::isinf(s.scr));
  const ScrResult outside = signal_to_clutter(flat, 50, 50, 4, 4, 2);
  EXPECT_FALSE(outside.valid);
  EXPECT_EQ(outside.target_pixels, 0);
  EXPECT_THROW(signal_to_clutter(flat, 0, 0, -1, 2, 2), jfd3::Error);
  EXPECT_THROW(signal_to_clutter(flat, 0, 0, NAN, 2, 2), jfd3::Error);
}

// Writes a version 1.0 .npy of float32 with the given shape.
std::string write_npy(const std::string& name, const std::string& shape,
                      const std::vector<float>& data) {
  const std::string path = ::testing::TempDir() + "jfd3_scr_" + std::to_string(::getpid()) + name;
  std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': " + shape + ", }";
  while ((10 + header.size() + 1) % 64) header += ' ';
  header += '\n';
  std::ofstream out(path, std::ios::binary);
  out.write("\x93NUMPY\x01\x00", 8);
  const uint16_t len = static_cast<uint16_t>(header.size());
  const char le[2] = {static_cast<char>(len & 0xff), static_cast<char>(len >> 8)};
  out.write(le, 2);
  out << header;
  out.write(reinterpret_cast<const char*>(data.data()), data.size() * sizeof(float));
  return path;
}

TEST(Npy, ReadsMapsAndAveragesChannels) {
  const std::string two_d = write_npy("a.npy", "(2, 3)", {1, 2, 3, 4, 5, 6});
  const cv::Mat a = jfd3::data::read_npy_map(two_d);
  ASSERT_EQ(a.rows, 2);
  ASSERT_EQ(a.cols, 3);
  EXPECT_EQ(a.at<float>(1, 2), 6.0f);
  // [2, 1, 2]: channel mean of (0, 2) and (4, 6) -> (2, 4).
  const std::string chw = write_npy("b.npy", "(2, 1, 2)", {0, 2, 4, 6});
  const cv::Mat b = jfd3::data::read_npy_map(chw);
  ASSERT_EQ(b.rows, 1);
  ASSERT_EQ(b.cols, 2);
  EXPECT_EQ(b.at<float>(0, 0), 2.0f);
  EXPECT_EQ(b.at<float>(0, 1), 4.0f);
  const std::string truncated = write_npy("c.npy", "(4, 4)", {1, 2, 3});
  EXPECT_THROW(jfd3::data::read_npy_map(truncated), jfd3::Error);
  for (const std::string& p : {two_d, chw, truncated}) std::remove(p.c_str());
}

}  // namespace
