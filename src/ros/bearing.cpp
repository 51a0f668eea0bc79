#include "jfd3_ros/bearing.h"

#include <cmath>

namespace jfd3_ros {

bool BearingModel::set_camera_info(const sensor_msgs::CameraInfo& info, std::string* why) {
  valid_ = false;
  if (info.K[0] == 0.0 || info.K[4] == 0.0) {
    *why = "camera_info is uncalibrated (K[0] or K[4] is 0)";
    return false;
  }
  sensor_msgs::CameraInfo fixed = info;
  bool p_empty = true;
  for (double p : info.P) p_empty = p_empty && p == 0.0;
  if (p_empty) {
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) fixed.P[r * 4 + c] = info.K[r * 3 + c];
  }
  if (fixed.P[0] == 0.0 || fixed.P[5] == 0.0) {
    *why = "camera_info has a zero focal length in P";
    return false;
  }
  // An all-zero R (also left empty by some drivers) would collapse every ray; identity is what
  // a monocular camera means.
  bool r_empty = true;
  for (double r : info.R) r_empty = r_empty && r == 0.0;
  if (r_empty) fixed.R = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  model_.fromCameraInfo(fixed);
  valid_ = true;
  return true;
}

Vec3 BearingModel::optical_ray(double u, double v) const {
  // ROS intrinsics put the centre of pixel (0, 0) at (0, 0); the boxes put it at (0.5, 0.5).
  const cv::Point2d raw(u - 0.5, v - 0.5);
  const cv::Point2d rect = model_.rectifyPoint(raw);
  const cv::Point3d ray = model_.projectPixelTo3dRay(rect);
  return normalized(Vec3{ray.x, ray.y, ray.z});
}

Vec3 normalized(const Vec3& v) {
  const double n = std::sqrt(v.x * v.x + v.y * v.y + v.z * v.z);
  if (n == 0.0) return v;
  return Vec3{v.x / n, v.y / n, v.z / n};
}

AzEl azimuth_elevation_body(const Vec3& v) {
  return AzEl{std::atan2(v.y, v.x), std::atan2(v.z, std::hypot(v.x, v.y))};
}

AzEl azimuth_elevation_optical(const Vec3& v) {
  return azimuth_elevation_body(Vec3{v.z, -v.x, -v.y});
}

sensor_msgs::CameraInfo pinhole_camera_info(const std::string& frame_id, int width, int height,
                                            double fx, double fy, double cx, double cy) {
  sensor_msgs::CameraInfo info;
  info.header.frame_id = frame_id;
  info.width = width;
  info.height = height;
  info.distortion_model = "plumb_bob";
  info.D = {0, 0, 0, 0, 0};
  info.K = {fx, 0, cx, 0, fy, cy, 0, 0, 1};
  info.R = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  info.P = {fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0};
  return info;
}

}  // namespace jfd3_ros
