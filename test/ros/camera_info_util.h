// A distortion-free pinhole sensor_msgs/CameraInfo, for the bearing gtest and the rostests
// (ros_test_util.h): K and P from fx, fy, cx, cy, identity R.
#pragma once
#include <string>

#include <sensor_msgs/CameraInfo.h>

namespace jfd3_ros_test {

inline sensor_msgs::CameraInfo camera_info(const std::string& frame_id, int w, int h, double fx,
                                           double fy, double cx, double cy) {
  sensor_msgs::CameraInfo info;
  info.header.frame_id = frame_id;
  info.width = w;
  info.height = h;
  info.distortion_model = "plumb_bob";
  info.D = {0, 0, 0, 0, 0};
  info.K = {fx, 0, cx, 0, fy, cy, 0, 0, 1};
  info.R = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  info.P = {fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0};
  return info;
}

}  // namespace jfd3_ros_test
