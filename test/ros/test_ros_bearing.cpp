// Bearing geometry (include/jfd3_ros/bearing.h) against hand-computed rays and OpenCV's own
// projection, without a ROS master.
#include <cmath>

#include <gtest/gtest.h>
#include <opencv2/calib3d.hpp>

#include "jfd3_ros/bearing.h"

namespace {

constexpr double kDeg = M_PI / 180.0;

// The bearing tests' camera: fx, fy, cx, cy first, as the formulas read.
sensor_msgs::CameraInfo pinhole(double fx, double fy, double cx, double cy, int w, int h) {
  return jfd3_ros::pinhole_camera_info("", w, h, fx, fy, cx, cy);
}

void expect_vec_near(const jfd3_ros::Vec3& a, double x, double y, double z, double tol,
                     const std::string& what) {
  EXPECT_NEAR(a.x, x, tol) << what;
  EXPECT_NEAR(a.y, y, tol) << what;
  EXPECT_NEAR(a.z, z, tol) << what;
}

TEST(Bearing, PinholeRayIsHandComputed) {
  const double fx = 400, fy = 420, cx = 159.5, cy = 127.5;
  jfd3_ros::BearingModel model;
  std::string why;
  ASSERT_TRUE(model.set_camera_info(pinhole(fx, fy, cx, cy, 320, 256), &why)) << why;
  // Box-convention points: pixel (i, j) has its centre at (i + 0.5, j + 0.5).
  const double points[][2] = {{160, 128}, {0.5, 0.5}, {320, 256}, {250.25, 40.75}};
  for (const auto& p : points) {
    const double x = (p[0] - 0.5 - cx) / fx, y = (p[1] - 0.5 - cy) / fy;
    const double n = std::sqrt(x * x + y * y + 1);
    expect_vec_near(model.optical_ray(p[0], p[1]), x / n, y / n, 1 / n, 1e-9,
                    "u=" + std::to_string(p[0]) + " v=" + std::to_string(p[1]));
  }
  // The image centre looks straight down the optical axis.
  expect_vec_near(model.optical_ray(160, 128), 0, 0, 1, 1e-12, "centre");
}

TEST(Bearing, DistortedPixelMapsBackToItsRay) {
  sensor_msgs::CameraInfo info = pinhole(300, 300, 160, 128, 320, 256);
  info.D = {-0.25, 0.08, 0.001, -0.002, 0.0};
  jfd3_ros::BearingModel model;
  std::string why;
  ASSERT_TRUE(model.set_camera_info(info, &why)) << why;
  const cv::Matx33d K(300, 0, 160, 0, 300, 128, 0, 0, 1);
  const std::vector<double> D(info.D.begin(), info.D.end());
  for (double ax : {-0.3, 0.0, 0.2}) {
    for (double ay : {-0.25, 0.1}) {
      // A known direction, projected through the distorted camera, and back.
      const std::vector<cv::Point3d> ray = {{std::tan(ax), std::tan(ay), 1.0}};
      std::vector<cv::Point2d> pixel;
      cv::projectPoints(ray, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), K, D, pixel);
      const jfd3_ros::Vec3 want = jfd3_ros::normalized({ray[0].x, ray[0].y, ray[0].z});
      expect_vec_near(model.optical_ray(pixel[0].x + 0.5, pixel[0].y + 0.5), want.x, want.y, want.z,
                      1e-4, "ax=" + std::to_string(ax) + " ay=" + std::to_string(ay));
    }
  }
}

TEST(Bearing, EmptyProjectionAndRotationFallBackToK) {
  sensor_msgs::CameraInfo info = pinhole(250, 250, 63.5, 79.5, 128, 160);
  info.P.fill(0.0);
  info.R.fill(0.0);
  info.D.clear();
  jfd3_ros::BearingModel model;
  std::string why;
  ASSERT_TRUE(model.set_camera_info(info, &why)) << why;
  const double x = (100 - 0.5 - 63.5) / 250, y = (20 - 0.5 - 79.5) / 250;
  const double n = std::sqrt(x * x + y * y + 1);
  expect_vec_near(model.optical_ray(100, 20), x / n, y / n, 1 / n, 1e-9, "P = [K|0]");
}

TEST(Bearing, UncalibratedInfoIsRefused) {
  sensor_msgs::CameraInfo info;  // all zero, as uncalibrated drivers publish
  jfd3_ros::BearingModel model;
  std::string why;
  EXPECT_FALSE(model.set_camera_info(info, &why));
  EXPECT_FALSE(model.valid());
  EXPECT_NE(why.find("uncalibrated"), std::string::npos) << why;
}

TEST(Bearing, BodyAnglesFollowRep103) {
  using jfd3_ros::azimuth_elevation_body;
  EXPECT_NEAR(azimuth_elevation_body({1, 0, 0}).azimuth, 0, 1e-12);
  EXPECT_NEAR(azimuth_elevation_body({1, 0, 0}).elevation, 0, 1e-12);
  EXPECT_NEAR(azimuth_elevation_body({0, 1, 0}).azimuth, 90 * kDeg, 1e-12);    // left
  EXPECT_NEAR(azimuth_elevation_body({1, -1, 0}).azimuth, -45 * kDeg, 1e-12);  // right
  EXPECT_NEAR(azimuth_elevation_body({1, 0, 1}).elevation, 45 * kDeg, 1e-12);  // up
  EXPECT_NEAR(azimuth_elevation_body({0, 0, -1}).elevation, -90 * kDeg, 1e-12);
  const jfd3_ros::AzEl a = azimuth_elevation_body({-1, 0, 0});  // behind
  EXPECT_NEAR(std::abs(a.azimuth), 180 * kDeg, 1e-12);
}

TEST(Bearing, OpticalAnglesMapToBodyAxes) {
  using jfd3_ros::azimuth_elevation_optical;
  EXPECT_NEAR(azimuth_elevation_optical({0, 0, 1}).azimuth, 0, 1e-12);
  EXPECT_NEAR(azimuth_elevation_optical({0, 0, 1}).elevation, 0, 1e-12);
  // Right of the image centre (+x optical) is negative azimuth; above it (-y) positive elevation.
  EXPECT_NEAR(azimuth_elevation_optical({1, 0, 1}).azimuth, -45 * kDeg, 1e-12);
  EXPECT_NEAR(azimuth_elevation_optical({0, -1, 1}).elevation, 45 * kDeg, 1e-12);
  EXPECT_NEAR(azimuth_elevation_optical({0, 1, 1}).elevation, -45 * kDeg, 1e-12);
}

}  // namespace
