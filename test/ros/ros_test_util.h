// Shared by the rostest binaries of test/ros/ (test_ros_detector.cpp, test_ros_reliability.cpp):
// synthetic frames, the /diagnostics observer and one camera's topics. Every wait is on a
// condition with a (wall-clock) timeout, never a bare sleep.
#pragma once
#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <map>
#include <mutex>
#include <string>
#include <vector>

#include <diagnostic_msgs/DiagnosticArray.h>
#include <gtest/gtest.h>
#include <ros/ros.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <tf2/LinearMath/Matrix3x3.h>
#include <tf2/LinearMath/Quaternion.h>
#include <boost/make_shared.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "jfd3_ros/DetectionArray.h"
#include "jfd3_ros/bearing.h"

namespace jfd3_ros_test {

inline constexpr double kDeg = M_PI / 180.0;
inline constexpr double kTimeout = 30.0;  // s; generous: the CI machine is small and shared

// Waits (wall clock) until pred() holds; pred runs under `mutex`.
inline bool wait_until(std::mutex& mutex, std::condition_variable& cv, double timeout,
                       const std::function<bool()>& pred) {
  std::unique_lock<std::mutex> lock(mutex);
  return cv.wait_for(lock, std::chrono::duration<double>(timeout), pred);
}

// ----- Synthetic frames ------------------------------------------------------------------------

// Noise with two warm blobs (a stand-in for a small target), fixed seed.
inline cv::Mat scene8(int h, int w, int seed) {
  cv::Mat m(h, w, CV_8UC1);
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::NORMAL, 60, 8);
  cv::circle(m, {w / 3, h / 3}, std::max(2, w / 40), 230, -1);
  cv::circle(m, {2 * w / 3, h / 2}, std::max(2, w / 30), 200, -1);
  return m;
}

inline sensor_msgs::ImagePtr to_msg(const cv::Mat& m, const std::string& encoding,
                                    const std::string& frame_id, const ros::Time& stamp,
                                    bool big_endian = false) {
  auto img = boost::make_shared<sensor_msgs::Image>();
  img->header.stamp = stamp;
  img->header.frame_id = frame_id;
  img->width = m.cols;
  img->height = m.rows;
  img->encoding = encoding;
  img->is_bigendian = big_endian;
  img->step = static_cast<uint32_t>(m.cols * m.elemSize());
  img->data.resize(static_cast<size_t>(img->step) * m.rows);
  for (int r = 0; r < m.rows; ++r) {
    uint8_t* dst = &img->data[static_cast<size_t>(r) * img->step];
    std::memcpy(dst, m.ptr(r), img->step);
    if (big_endian && m.elemSize() == 2)
      for (uint32_t i = 0; i + 1 < img->step; i += 2) std::swap(dst[i], dst[i + 1]);
  }
  return img;
}

inline sensor_msgs::ImagePtr mono8_msg(int h, int w, const std::string& frame_id,
                                       const ros::Time& stamp, int seed = 1) {
  return to_msg(scene8(h, w, seed), "mono8", frame_id, stamp);
}

inline sensor_msgs::CameraInfo camera_info(const std::string& frame_id, int w, int h, double fx,
                                           double fy, double cx, double cy) {
  return jfd3_ros::pinhole_camera_info(frame_id, w, h, fx, fy, cx, cy);
}

// Rotation taking optical-frame vectors into a parent frame where the camera body (x fwd, y
// left, z up) is turned by yaw and pitch.
inline tf2::Matrix3x3 parent_from_optical(double yaw, double pitch) {
  tf2::Quaternion body;
  body.setRPY(0, pitch, yaw);
  return tf2::Matrix3x3(body) * tf2::Matrix3x3(0, 0, 1, -1, 0, 0, 0, -1, 0);
}

// ----- Observers ---------------------------------------------------------------------------------

// /diagnostics, newest status per name.
class Diagnostics {
 public:
  explicit Diagnostics(ros::NodeHandle& nh)
      : sub_(nh.subscribe("/diagnostics", 100, &Diagnostics::cb, this)) {}

  void cb(const diagnostic_msgs::DiagnosticArrayConstPtr& msg) {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      for (const auto& s : msg->status) {
        latest_[s.name] = s;
        ++reports_[s.name];
      }
    }
    cv_.notify_all();
  }

  // Waits for a status called `name` for which pred holds; returns it (empty name on timeout).
  diagnostic_msgs::DiagnosticStatus wait_for(
      const std::string& name,
      const std::function<bool(const diagnostic_msgs::DiagnosticStatus&)>& pred,
      double timeout = kTimeout) {
    diagnostic_msgs::DiagnosticStatus found;
    wait_until(mutex_, cv_, timeout, [&] {
      auto it = latest_.find(name);
      if (it == latest_.end() || !pred(it->second)) return false;
      found = it->second;
      return true;
    });
    return found;
  }

  // As wait_for, but only from the `fresh`-th report of `name` that arrives after the call on:
  // the newest one held may predate what the caller just did (frames it sent, a clock it moved).
  diagnostic_msgs::DiagnosticStatus wait_for_new(
      const std::string& name,
      const std::function<bool(const diagnostic_msgs::DiagnosticStatus&)>& pred,
      double timeout = kTimeout, uint64_t fresh = 2) {
    uint64_t start;
    {
      std::lock_guard<std::mutex> lock(mutex_);
      start = reports_[name];
    }
    return wait_for(
        name,
        [&](const diagnostic_msgs::DiagnosticStatus& s) {
          return reports_[name] >= start + fresh && pred(s);  // called with mutex_ held
        },
        timeout);
  }

  static std::string value(const diagnostic_msgs::DiagnosticStatus& s, const std::string& key) {
    for (const auto& kv : s.values)
      if (kv.key == key) return kv.value;
    return "<missing " + key + ">";
  }
  static double number(const diagnostic_msgs::DiagnosticStatus& s, const std::string& key) {
    return std::atof(value(s, key).c_str());
  }

 private:
  std::mutex mutex_;
  std::condition_variable cv_;
  std::map<std::string, diagnostic_msgs::DiagnosticStatus> latest_;
  std::map<std::string, uint64_t> reports_;  // how many reports of each name arrived
  ros::Subscriber sub_;
};

// One detector's topics under its camera namespace.
class Camera {
 public:
  Camera(ros::NodeHandle& nh, const std::string& ns, bool subscribe_outputs = true) : ns_(ns) {
    image_pub_ = nh.advertise<sensor_msgs::Image>(ns + "/image_raw", 1);
    info_pub_ = nh.advertise<sensor_msgs::CameraInfo>(ns + "/camera_info", 1, /*latch=*/true);
    if (subscribe_outputs) subscribe_detections(nh);
  }

  void subscribe_detections(ros::NodeHandle& nh) {
    detections_sub_ = nh.subscribe(ns_ + "/detections", 100, &Camera::on_array, this,
                                   ros::TransportHints().tcpNoDelay());
  }
  void unsubscribe_detections() { detections_sub_.shutdown(); }

  // The detector is up when it subscribes to our image topic.
  bool wait_for_detector(double timeout = 60.0) {
    const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(timeout);
    while (image_pub_.getNumSubscribers() == 0 ||
           (detections_sub_ && detections_sub_.getNumPublishers() == 0)) {
      if (ros::WallTime::now() > end || !ros::ok()) return false;
      ros::WallDuration(0.02).sleep();
    }
    return true;
  }

  void on_array(const jfd3_ros::DetectionArrayConstPtr& msg) {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      arrays_.push_back(msg);
    }
    cv_.notify_all();
  }

  // Publishes `img` (stamped now, unless stamped already) and waits for the array of that stamp.
  jfd3_ros::DetectionArrayConstPtr detect(const sensor_msgs::ImagePtr& img,
                                          double timeout = kTimeout) {
    if (img->header.stamp.isZero()) img->header.stamp = unique_stamp();
    image_pub_.publish(img);
    return wait_for_stamp(img->header.stamp, timeout);
  }

  jfd3_ros::DetectionArrayConstPtr wait_for_stamp(const ros::Time& stamp,
                                                  double timeout = kTimeout) {
    jfd3_ros::DetectionArrayConstPtr found;
    wait_until(mutex_, cv_, timeout, [&] {
      for (const auto& a : arrays_)
        if (a->header.stamp == stamp) found = a;
      return found != nullptr;
    });
    return found;
  }

  std::vector<jfd3_ros::DetectionArrayConstPtr> arrays() {
    std::lock_guard<std::mutex> lock(mutex_);
    return arrays_;
  }
  // For waiting on the arrays with wait_until(mutex(), cv(), ...): arrays_locked() only there.
  std::mutex& mutex() { return mutex_; }
  std::condition_variable& cv() { return cv_; }
  const std::vector<jfd3_ros::DetectionArrayConstPtr>& arrays_locked() const { return arrays_; }

  // Stamps strictly increase, and stay close to now so stamp-to-publish is meaningful.
  ros::Time unique_stamp() {
    ros::Time t = ros::Time::now();
    if (t <= last_stamp_) t = last_stamp_ + ros::Duration(0, 1000);
    last_stamp_ = t;
    return t;
  }

  ros::Publisher image_pub_, info_pub_;

 private:
  std::string ns_;
  ros::Subscriber detections_sub_;
  std::mutex mutex_;
  std::condition_variable cv_;
  std::vector<jfd3_ros::DetectionArrayConstPtr> arrays_;
  ros::Time last_stamp_;
};

inline void expect_same_detections(const jfd3_ros::DetectionArray& a,
                                   const jfd3_ros::DetectionArray& b, const std::string& what) {
  ASSERT_EQ(a.detections.size(), b.detections.size()) << what;
  for (size_t i = 0; i < a.detections.size(); ++i) {
    const auto &x = a.detections[i], &y = b.detections[i];
    EXPECT_NEAR(x.x_min, y.x_min, 1e-3) << what << " #" << i;
    EXPECT_NEAR(x.y_min, y.y_min, 1e-3) << what << " #" << i;
    EXPECT_NEAR(x.x_max, y.x_max, 1e-3) << what << " #" << i;
    EXPECT_NEAR(x.y_max, y.y_max, 1e-3) << what << " #" << i;
    EXPECT_NEAR(x.score, y.score, 1e-5) << what << " #" << i;
    EXPECT_EQ(x.class_id, y.class_id) << what << " #" << i;
  }
}

inline void expect_sane_array(const jfd3_ros::DetectionArray& a, uint32_t w, uint32_t h,
                              float threshold) {
  EXPECT_EQ(a.image_width, w);
  EXPECT_EQ(a.image_height, h);
  float previous = 2.0f;
  for (const auto& d : a.detections) {
    EXPECT_LE(d.score, previous) << "sorted by descending score";
    previous = d.score;
    EXPECT_GE(d.score, threshold);
    EXPECT_LE(d.score, 1.0f);
    EXPECT_GE(d.x_min, 0.0f);
    EXPECT_GE(d.y_min, 0.0f);
    EXPECT_LE(d.x_max, static_cast<float>(w));
    EXPECT_LE(d.y_max, static_cast<float>(h));
    EXPECT_LE(d.x_min, d.x_max);
    EXPECT_LE(d.y_min, d.y_max);
    EXPECT_FALSE(d.class_name.empty());
  }
  EXPECT_GT(a.processing_ms, 0.0f);
  const float stages = a.preprocess_ms + a.fdd_ms + a.stem_fsgm_ms + a.backbone_ms + a.encoder_ms +
                       a.decoder_ms + a.postprocess_ms;
  EXPECT_NEAR(a.processing_ms, stages, 0.01f + 1e-3f * stages);
  EXPECT_GE(a.queue_wait_ms, 0.0f);
}

}  // namespace jfd3_ros_test
