// Motion-blur synthesis: the kernel, its application, PSNR, blur levels and level targeting,
// the last on real frames from ../shared/data (found through JFD3_DATA_DIR or the build's
// JFD3_SHARED_DATA; a missing data folder is a failure, not a skip).
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <string>

#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "jfd3/data/blur.h"
#include "jfd3/data/json_io.h"
#include "jfd3/error.h"

namespace {

using jfd3::data::BlurLevel;
using jfd3::data::BlurOptions;
using jfd3::data::BlurResult;
using jfd3::data::LevelTargeting;

std::string data_dir() {
  const char* env = std::getenv("JFD3_DATA_DIR");
  return env && *env ? env : JFD3_SHARED_DATA;
}

// A frame of the real data, or a test failure that says where it looked.
cv::Mat real_frame(const std::string& relative, int frame_index = -1) {
  const std::string path = data_dir() + "/" + relative;
  if (!std::filesystem::exists(path)) {
    ADD_FAILURE() << "real data not found: " << path
                  << " (the repository expects ../shared/data beside it; set JFD3_DATA_DIR)";
    return {};
  }
  if (frame_index < 0) return jfd3::data::read_image(path);
  cv::VideoCapture cap(path);
  cv::Mat frame;
  for (int i = 0; i <= frame_index; ++i) cap.read(frame);
  if (frame.empty()) ADD_FAILURE() << "cannot decode frame " << frame_index << " of " << path;
  cv::Mat grey;
  if (!frame.empty()) cv::cvtColor(frame, grey, cv::COLOR_BGR2GRAY);
  return grey;
}

// A textured 8-bit test image (deterministic).
cv::Mat texture(int rows = 64, int cols = 80, int type = CV_8UC1) {
  cv::Mat img(rows, cols, type);
  cv::randu(img, 0, type == CV_16UC1 ? 60000 : 255);
  cv::GaussianBlur(img, img, cv::Size(5, 5), 1.0);
  return img;
}

// Second moments of a kernel about its centre, x to the right and y up.
void moments(const cv::Mat& k, double& xx, double& yy, double& xy) {
  xx = yy = xy = 0;
  const int cy = k.rows / 2, cx = k.cols / 2;
  for (int r = 0; r < k.rows; ++r) {
    for (int c = 0; c < k.cols; ++c) {
      const double w = k.at<float>(r, c), x = c - cx, y = cy - r;
      xx += w * x * x, yy += w * y * y, xy += w * x * y;
    }
  }
}

TEST(MotionKernel, SumsToOneAndIsNonNegative) {
  for (double length : {1.5, 2.0, 3.3, 7.0, 20.5, 64.0, 128.0}) {
    for (double angle : {0.0, 17.0, 45.0, 90.0, 133.7, 271.0}) {
      const cv::Mat k = jfd3::data::motion_kernel(length, angle);
      ASSERT_EQ(k.type(), CV_32F);
      EXPECT_EQ(k.rows % 2, 1);
      EXPECT_EQ(k.cols % 2, 1);
      double lo;
      cv::minMaxLoc(k, &lo);
      EXPECT_GE(lo, 0.0);
      EXPECT_NEAR(cv::sum(k)[0], 1.0, 1e-5) << "length " << length << " angle " << angle;
    }
  }
}

TEST(MotionKernel, LengthUpToOneIsIdentity) {
  const cv::Mat img = texture();
  for (double length : {0.0, 0.5, 1.0}) {
    const cv::Mat k = jfd3::data::motion_kernel(length, 37.0);
    ASSERT_EQ(k.total(), 1u);
    EXPECT_EQ(k.at<float>(0, 0), 1.0f);
    cv::Mat out;
    jfd3::data::filter_float(img, k, cv::BORDER_REFLECT_101).convertTo(out, CV_8U);
    EXPECT_EQ(cv::norm(out, img, cv::NORM_INF), 0.0);
  }
  EXPECT_THROW(jfd3::data::motion_kernel(-1, 0), jfd3::Error);
  EXPECT_THROW(jfd3::data::motion_kernel(NAN, 0), jfd3::Error);
}

TEST(MotionKernel, AxisAlignedLengthsAreBoxes) {
  // Horizontal L = 5: the 5 x 1 rectangle covers 5 pixels exactly.
  const cv::Mat h = jfd3::data::motion_kernel(5, 0);
  ASSERT_EQ(h.rows, 1);
  ASSERT_EQ(h.cols, 5);
  for (int c = 0; c < 5; ++c) EXPECT_NEAR(h.at<float>(0, c), 0.2f, 1e-7);
  // Vertical: the transpose.
  const cv::Mat v = jfd3::data::motion_kernel(5, 90);
  ASSERT_EQ(v.rows, 5);
  ASSERT_EQ(v.cols, 1);
  for (int r = 0; r < 5; ++r) EXPECT_NEAR(v.at<float>(r, 0), 0.2f, 1e-6);
  // Sub-pixel: L = 4 covers [-2, 2], so the end pixels are half covered: [.5 1 1 1 .5] / 4.
  const cv::Mat f = jfd3::data::motion_kernel(4, 0);
  ASSERT_EQ(f.cols, 5);
  const float expected[5] = {0.125f, 0.25f, 0.25f, 0.25f, 0.125f};
  for (int c = 0; c < 5; ++c) EXPECT_NEAR(f.at<float>(0, c), expected[c], 1e-7);
}

TEST(MotionKernel, DirectionGivesTheExpectedAnisotropy) {
  double xx, yy, xy;
  // Along x: all spread in x. Horizontal L = 15 is 1/15 at x = -7 .. 7, a discrete uniform of
  // variance (15^2 - 1) / 12.
  moments(jfd3::data::motion_kernel(15, 0), xx, yy, xy);
  EXPECT_NEAR(xx, (15.0 * 15.0 - 1.0) / 12.0, 1e-5);
  EXPECT_NEAR(yy, 0.0, 1e-9);
  // 30 degrees counter-clockwise (y up): the principal axis of the covariance points at 30 deg.
  moments(jfd3::data::motion_kernel(21, 30), xx, yy, xy);
  const double axis = 0.5 * std::atan2(2 * xy, xx - yy) * 180.0 / M_PI;
  EXPECT_NEAR(axis, 30.0, 0.5);
  EXPECT_GT(xx, yy);
  // 45 degrees: equal spread in x and y, positive covariance; 135: negative.
  moments(jfd3::data::motion_kernel(21, 45), xx, yy, xy);
  EXPECT_NEAR(xx, yy, 1e-4);
  EXPECT_GT(xy, 0.0);
  moments(jfd3::data::motion_kernel(21, 135), xx, yy, xy);
  EXPECT_LT(xy, 0.0);

  // On an image: a horizontal blur leaves horizontal stripes alone and smears vertical ones.
  cv::Mat rows_img(40, 40, CV_8U), cols_img(40, 40, CV_8U);
  for (int r = 0; r < 40; ++r) {
    for (int c = 0; c < 40; ++c) {
      rows_img.at<uchar>(r, c) = (r / 4) % 2 ? 200 : 50;
      cols_img.at<uchar>(r, c) = (c / 4) % 2 ? 200 : 50;
    }
  }
  const cv::Mat k = jfd3::data::motion_kernel(9, 0);
  cv::Mat a, b;
  jfd3::data::filter_float(rows_img, k, cv::BORDER_REFLECT_101).convertTo(a, CV_8U);
  jfd3::data::filter_float(cols_img, k, cv::BORDER_REFLECT_101).convertTo(b, CV_8U);
  EXPECT_EQ(cv::norm(a, rows_img, cv::NORM_INF), 0.0);
  EXPECT_GT(cv::norm(b, cols_img, cv::NORM_INF), 50.0);
}

TEST(Psnr, KnownPairs) {
  cv::Mat a(10, 10, CV_8U, cv::Scalar(100)), b = a.clone();
  b.at<uchar>(3, 4) = 110;  // MSE = 100 / 100 = 1
  EXPECT_NEAR(jfd3::data::psnr(b, a), 20 * std::log10(255.0), 1e-12);
  EXPECT_NEAR(jfd3::data::psnr(b, a), 48.130803608679, 1e-9);
  EXPECT_TRUE(std::isinf(jfd3::data::psnr(a, a)));
  cv::Mat a16(10, 10, CV_16U, cv::Scalar(1000)), b16 = a16.clone();
  b16.at<uint16_t>(0, 0) = 1020;  // MSE = 400 / 100 = 4
  EXPECT_NEAR(jfd3::data::psnr(b16, a16), 10 * std::log10(65535.0 * 65535.0 / 4), 1e-9);
  EXPECT_NEAR(jfd3::data::psnr(b16, a16, 4095), 10 * std::log10(4095.0 * 4095.0 / 4), 1e-9);
}

TEST(BlurLevels, ClassificationAtTheBoundaries) {
  using jfd3::data::classify_psnr;
  EXPECT_EQ(classify_psnr(9.999), BlurLevel::kExtreme);
  EXPECT_EQ(classify_psnr(10.0), BlurLevel::kSevere);
  EXPECT_EQ(classify_psnr(19.999), BlurLevel::kSevere);
  EXPECT_EQ(classify_psnr(20.0), BlurLevel::kModerate);
  EXPECT_EQ(classify_psnr(22.4999), BlurLevel::kModerate);
  EXPECT_EQ(classify_psnr(22.5), BlurLevel::kMild);
  EXPECT_EQ(classify_psnr(31.999), BlurLevel::kMild);
  EXPECT_EQ(classify_psnr(32.0), BlurLevel::kNegligible);
  EXPECT_EQ(classify_psnr(INFINITY), BlurLevel::kNegligible);
  EXPECT_STREQ(jfd3::data::blur_level_name(BlurLevel::kModerate), "moderate");
  EXPECT_EQ(jfd3::data::blur_level_from_name("severe"), BlurLevel::kSevere);
  EXPECT_THROW(jfd3::data::blur_level_from_name("blurry"), jfd3::Error);
}

TEST(Synthesize, DeterministicFromSeedAndItem) {
  const cv::Mat img = texture();
  BlurOptions o;
  o.seed = 42;
  o.noise_sigma = 2.0;
  o.length_max = 20;
  const BlurResult a = jfd3::data::synthesize_blur(img, o, 7);
  jfd3::data::synthesize_blur(img, o, 3);  // other items in between change nothing
  const BlurResult b = jfd3::data::synthesize_blur(img, o, 7);
  EXPECT_EQ(a.length, b.length);
  EXPECT_EQ(a.angle_deg, b.angle_deg);
  EXPECT_EQ(cv::norm(a.blurred, b.blurred, cv::NORM_INF), 0.0);
  const BlurResult other_item = jfd3::data::synthesize_blur(img, o, 8);
  EXPECT_NE(a.angle_deg, other_item.angle_deg);
  o.seed = 43;
  const BlurResult other_seed = jfd3::data::synthesize_blur(img, o, 7);
  EXPECT_NE(a.length, other_seed.length);
  // The random stream is ours (mt19937_64 + our own uniform/normal), not the library's
  // distributions: these values hold on any platform.
  jfd3::data::Rng rng(jfd3::data::derive_seed(42, 7));
  const double u = rng.uniform();
  EXPECT_GE(u, 0.0);
  EXPECT_LT(u, 1.0);
  EXPECT_NEAR(a.angle_deg, u * 180.0, 1e-12);
}

TEST(Synthesize, KeepsDepthAndChannels) {
  BlurOptions o;
  o.length_min = o.length_max = 9;
  for (int type : {CV_8UC1, CV_16UC1, CV_8UC3}) {
    const cv::Mat img = texture(48, 64, type);
    const BlurResult r = jfd3::data::synthesize_blur(img, o, 0);
    EXPECT_EQ(r.blurred.type(), img.type());
    EXPECT_EQ(r.blurred.size(), img.size());
    EXPECT_GT(cv::norm(r.blurred, img, cv::NORM_INF), 0.0);
  }
  // 16-bit values above 255 survive, and PSNR uses the 16-bit peak.
  cv::Mat img16 = texture(48, 64, CV_16UC1);
  const BlurResult r16 = jfd3::data::synthesize_blur(img16, o, 0);
  double hi;
  cv::minMaxLoc(r16.blurred, nullptr, &hi);
  EXPECT_GT(hi, 1000.0);
  EXPECT_NEAR(r16.psnr, jfd3::data::psnr(r16.blurred, img16, 65535), 1e-9);
  cv::Mat f32(8, 8, CV_32F, cv::Scalar(0.5));
  EXPECT_THROW(jfd3::data::synthesize_blur(f32, o, 0), jfd3::Error);
}

TEST(Synthesize, BorderModesDiffer) {
  const cv::Mat img = texture();
  BlurOptions o;
  o.length_min = o.length_max = 15;
  o.angle_min = o.angle_max = 0;
  o.border = cv::BORDER_REPLICATE;
  const BlurResult rep = jfd3::data::synthesize_blur(img, o, 0);
  o.border = cv::BORDER_REFLECT_101;
  const BlurResult ref = jfd3::data::synthesize_blur(img, o, 0);
  // Same in the middle, different within half a kernel of the left and right edges.
  const cv::Rect middle(8, 0, img.cols - 16, img.rows);
  EXPECT_EQ(cv::norm(rep.blurred(middle), ref.blurred(middle), cv::NORM_INF), 0.0);
  EXPECT_GT(cv::norm(rep.blurred, ref.blurred, cv::NORM_INF), 0.0);
}

TEST(Synthesize, NoiseIsSeededAndLowersPsnr) {
  const cv::Mat img = texture();
  BlurOptions o;
  o.length_min = o.length_max = 1;  // no blur: only noise
  o.noise_sigma = 5.0;
  const BlurResult r = jfd3::data::synthesize_blur(img, o, 0);
  // Noise of std 5 DN (rounded, a little clipped): PSNR near 20 log10(255 / 5) = 34.2 dB.
  EXPECT_NEAR(r.psnr, 20 * std::log10(255.0 / 5.0), 0.5);
  EXPECT_EQ(cv::norm(r.blurred, jfd3::data::synthesize_blur(img, o, 0).blurred, cv::NORM_INF), 0);
}

TEST(Targeting, BalancedIsExactPerBlockOfThree) {
  BlurOptions o;
  o.targeting = LevelTargeting::kBalanced;
  o.seed = 5;
  int count[5] = {0, 0, 0, 0, 0};
  for (uint64_t block = 0; block < 100; ++block) {
    int seen = 0;
    for (uint64_t i = 0; i < 3; ++i) {
      const BlurLevel l = jfd3::data::target_level_for(o, block * 3 + i);
      seen |= 1 << static_cast<int>(l);
      ++count[static_cast<int>(l)];
    }
    EXPECT_EQ(seen, (1 << static_cast<int>(BlurLevel::kSevere)) |
                        (1 << static_cast<int>(BlurLevel::kModerate)) |
                        (1 << static_cast<int>(BlurLevel::kMild)));
  }
  EXPECT_EQ(count[static_cast<int>(BlurLevel::kSevere)], 100);
  o.targeting = LevelTargeting::kMix;
  o.mix = {0, 1, 0};
  for (uint64_t i = 0; i < 20; ++i)
    EXPECT_EQ(jfd3::data::target_level_for(o, i), BlurLevel::kModerate);
}

TEST(Targeting, LandsInRangeOnARealFrame) {
  // Frame 0 of a svanstrom_ir video (320x256, sky, horizon and a mast).
  const cv::Mat frame = real_frame("svanstrom_ir/videos/IR_AIRPLANE_005.mp4", 0);
  ASSERT_FALSE(frame.empty());
  BlurOptions o;
  o.targeting = LevelTargeting::kFixed;
  o.length_max = 128;
  for (BlurLevel level : {BlurLevel::kSevere, BlurLevel::kModerate, BlurLevel::kMild}) {
    o.fixed_level = level;
    for (uint64_t item = 0; item < 2; ++item) {
      const BlurResult r = jfd3::data::synthesize_blur(frame, o, item);
      const auto band = jfd3::data::blur_level_range(level);
      EXPECT_TRUE(r.target_reached) << jfd3::data::blur_level_name(level) << " item " << item;
      EXPECT_EQ(r.level, level);
      EXPECT_GE(r.psnr, band[0]);
      EXPECT_LT(r.psnr, band[1]);
      EXPECT_NEAR(r.psnr, r.target_psnr, o.psnr_tolerance + 0.2);
      EXPECT_NEAR(r.psnr, jfd3::data::psnr(r.blurred, frame), 1e-9);  // recorded = measured
      EXPECT_LE(r.search_steps, o.max_search_steps);
    }
  }
}

TEST(Targeting, UnreachableLevelIsReportedHonestly) {
  // An Anti-UAV frame is mostly flat sky: no motion blur up to 128 px gets it below 20 dB.
  const cv::Mat frame = real_frame("antiuav_zhaoj9014/images/20190925_101846_1_1_0.jpg");
  ASSERT_FALSE(frame.empty());
  BlurOptions o;
  o.targeting = LevelTargeting::kFixed;
  o.fixed_level = BlurLevel::kSevere;
  o.length_max = 128;
  const BlurResult r = jfd3::data::synthesize_blur(frame, o, 0);
  EXPECT_FALSE(r.target_reached);
  EXPECT_EQ(r.target_level, BlurLevel::kSevere);
  EXPECT_EQ(r.level, jfd3::data::classify_psnr(r.psnr));  // what was made, not what was asked
  EXPECT_GE(r.psnr, 20.0);
  EXPECT_EQ(r.length, 128.0);  // the closest the range allows

  // A constant frame cannot be blurred at all.
  const cv::Mat flat(32, 32, CV_8U, cv::Scalar(77));
  o.fixed_level = BlurLevel::kMild;
  const BlurResult f = jfd3::data::synthesize_blur(flat, o, 0);
  EXPECT_FALSE(f.target_reached);
  EXPECT_EQ(f.level, BlurLevel::kNegligible);
}

TEST(Synthesize, RejectsBadOptions) {
  const cv::Mat img = texture();
  BlurOptions o;
  o.length_min = 10;
  o.length_max = 5;
  EXPECT_THROW(jfd3::data::synthesize_blur(img, o, 0), jfd3::Error);
  o = BlurOptions();
  o.noise_sigma = -1;
  EXPECT_THROW(jfd3::data::synthesize_blur(img, o, 0), jfd3::Error);
  o = BlurOptions();
  o.targeting = LevelTargeting::kMix;
  o.mix = {0, 0, 0};
  EXPECT_THROW(jfd3::data::synthesize_blur(img, o, 0), jfd3::Error);
}

}  // namespace
