// Bearings of image points: pixel -> rectified pixel -> unit ray in the camera's optical frame, and
// azimuth/elevation of a direction (ros_conventions.md §3.1 rule 4, §3.3).
//
// Frames (REP 103):
//   optical frame (sensor_msgs/Image): z forward along the optical axis, x right, y down.
//   body frame (a gimbal base, base_link): x forward, y left, z up.
// Angles:
//   body:    azimuth = atan2(y, x) (positive = left of +x), elevation = atan2(z, hypot(x, y))
//            (positive = up).
//   optical: the same angles after mapping the optical axes onto body axes (forward = +z,
//            left = -x, up = -y), so a target right of the image centre has negative azimuth and
//            one above it positive elevation.
//
// No ROS master is involved: this is plain geometry over image_geometry's camera model, so it has
// its own gtest (test/ros/test_bearing.cpp).
#pragma once

#include <string>

#include <image_geometry/pinhole_camera_model.h>
#include <sensor_msgs/CameraInfo.h>

namespace jfd3_ros {

struct Vec3 {
  double x = 0, y = 0, z = 0;
};

struct AzEl {
  double azimuth = 0;    // [rad]
  double elevation = 0;  // [rad]
};

// The camera model of a CameraInfo, or why it cannot give bearings. Calibrated means K[0] != 0.
// A CameraInfo with an all-zero P (some drivers leave it empty) gets P = [K | 0], i.e. the
// rectified image has the raw image's intrinsics.
class BearingModel {
 public:
  // Returns false (and sets *why) when the info cannot be used: uncalibrated (K[0] == 0) or a
  // zero focal length in P.
  bool set_camera_info(const sensor_msgs::CameraInfo& info, std::string* why);
  bool valid() const { return valid_; }
  const image_geometry::PinholeCameraModel& model() const { return model_; }

  // Unit ray through the raw-image pixel (u, v) (pixel centres at +0.5, the detection boxes'
  // convention), in the optical frame. The point is rectified first, then back-projected.
  Vec3 optical_ray(double u, double v) const;

 private:
  image_geometry::PinholeCameraModel model_;
  bool valid_ = false;
};

// A distortion-free pinhole CameraInfo: K and P from fx, fy, cx, cy, identity R (jfd3_make_bag's
// synthetic intrinsics, the tests' cameras).
sensor_msgs::CameraInfo pinhole_camera_info(const std::string& frame_id, int width, int height,
                                            double fx, double fy, double cx, double cy);

Vec3 normalized(const Vec3& v);
AzEl azimuth_elevation_body(const Vec3& v);
AzEl azimuth_elevation_optical(const Vec3& v);

}  // namespace jfd3_ros
