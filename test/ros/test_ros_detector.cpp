// rostests of the jfd3_ros/Detector nodelet's wiring: synthetic frames in, invariants out
// (STYLE.md 11). The graph comes from the .test file that runs this binary with a filter:
//   detector_nodelet.test  Nodelet.*  one manager with five detectors (cam_a .. cam_x, below)
//   detector_node.test     Node.*     the rosrun executable, standalone
//   bag.test               Bag.*      bag.launch over a bag written by jfd3_make_bag
//   measure_latency.test   Measure.*  by hand: latency and drops of a camera-like stream
// The model is the fixed-seed random reference weights: real detections, meaningless scores.
// Every wait is on a condition with a (wall-clock) timeout, never a bare sleep.
#include <algorithm>
#include <cmath>
#include <condition_variable>
#include <functional>
#include <map>
#include <mutex>
#include <set>
#include <string>
#include <vector>

#include <diagnostic_msgs/DiagnosticArray.h>
#include <dynamic_reconfigure/Reconfigure.h>
#include <gtest/gtest.h>
#include <nodelet/NodeletList.h>
#include <ros/ros.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <tf2/LinearMath/Matrix3x3.h>
#include <tf2/LinearMath/Quaternion.h>
#include <tf2_ros/static_transform_broadcaster.h>
#include <visualization_msgs/MarkerArray.h>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "jfd3_ros/DetectionArray.h"
#include "ros_test_util.h"

namespace {

using namespace jfd3_ros_test;  // NOLINT: the shared test helpers

// ----- The shared graph of detector_nodelet.test -------------------------------------------------
//   cam_a  score_threshold 0, target_frame gimbal_base, max_pixels 1e6 (most tests)
//   cam_b  score_threshold 0.99 (the empty scene)
//   cam_c  input_size_policy native, target_frame missing_frame
//   cam_l  lazy, score_threshold 0, no camera_info
//   cam_x  a model file that does not exist
struct Graph {
  ros::NodeHandle nh;
  Diagnostics diagnostics{nh};
  Camera a{nh, "/cam_a"}, b{nh, "/cam_b"}, c{nh, "/cam_c"};
  Camera l{nh, "/cam_l", /*subscribe_outputs=*/false};
  Camera x{nh, "/cam_x"};
  tf2_ros::StaticTransformBroadcaster tf;
};
Graph* graph = nullptr;

class Nodelet : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    graph = new Graph;
    // The gimbal: camera body yawed 30 deg left and pitched 10 deg up, 0.1 m ahead, 0.3 m up.
    geometry_msgs::TransformStamped t;
    t.header.stamp = ros::Time::now();
    t.header.frame_id = "gimbal_base";
    t.child_frame_id = "cam_a_optical";
    t.transform.translation.x = 0.1;
    t.transform.translation.z = 0.3;
    tf2::Quaternion q;
    parent_from_optical(30 * kDeg, -10 * kDeg).getRotation(q);
    t.transform.rotation.x = q.x();
    t.transform.rotation.y = q.y();
    t.transform.rotation.z = q.z();
    t.transform.rotation.w = q.w();
    graph->tf.sendTransform(t);
  }
  static void TearDownTestSuite() {
    delete graph;
    graph = nullptr;
  }
  void SetUp() override {
    ASSERT_TRUE(graph->a.wait_for_detector()) << "cam_a's detector never subscribed";
  }
};

TEST_F(Nodelet, LoadsInTheManager) {
  nodelet::NodeletList list;
  ASSERT_TRUE(ros::service::waitForService("/manager/list", ros::Duration(kTimeout)));
  ASSERT_TRUE(ros::service::call("/manager/list", list));
  for (const char* name :
       {"/cam_a/detector", "/cam_b/detector", "/cam_c/detector", "/cam_l/detector"}) {
    EXPECT_NE(std::find(list.response.nodelets.begin(), list.response.nodelets.end(), name),
              list.response.nodelets.end())
        << name << " is not loaded in /manager";
  }
}

TEST_F(Nodelet, FrameGivesAnArrayWithItsStampAndFrame) {
  auto img = mono8_msg(128, 160, "cam_a_optical", ros::Time(0));
  const auto a = graph->a.detect(img);
  ASSERT_TRUE(a) << "no detection array for the frame";
  EXPECT_EQ(a->header.stamp, img->header.stamp);
  EXPECT_EQ(a->header.frame_id, "cam_a_optical");
  expect_sane_array(*a, 160, 128, 0.0f);
  EXPECT_FALSE(a->detections.empty()) << "score_threshold 0 keeps the model's best boxes";
  EXPECT_LE(a->detections.size(), 100u);
  EXPECT_EQ(a->detections.front().class_name.rfind("class_", 0), std::string::npos)
      << "class names come from the model";
}

TEST_F(Nodelet, EmptySceneGivesAnEmptyArray) {
  ASSERT_TRUE(graph->b.wait_for_detector());
  auto img =
      to_msg(cv::Mat(128, 160, CV_8UC1, cv::Scalar(50)), "mono8", "cam_b_optical", ros::Time(0));
  const auto a = graph->b.detect(img);
  ASSERT_TRUE(a) << "an empty scene must still give an array";
  EXPECT_TRUE(a->detections.empty()) << "nothing scores 0.99 with the reference weights";
  EXPECT_EQ(a->header.stamp, img->header.stamp);
  EXPECT_EQ(a->header.frame_id, "cam_b_optical");
  expect_sane_array(*a, 160, 128, 0.99f);
}

TEST_F(Nodelet, EachEncodingWorks) {
  const cv::Mat grey = scene8(128, 160, 7);
  cv::Mat wide;
  grey.convertTo(wide, CV_16UC1, 40.0, 3000.0);  // 14-bit-like IR counts
  cv::Mat bgr;
  cv::merge(std::vector<cv::Mat>{grey, 255 - grey, grey / 2}, bgr);
  cv::Mat rgb;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);

  const std::string f = "cam_a_optical";
  const auto mono8 = graph->a.detect(to_msg(grey, "mono8", f, ros::Time(0)));
  const auto mono16 = graph->a.detect(to_msg(wide, "mono16", f, ros::Time(0)));
  const auto u16 = graph->a.detect(to_msg(wide, "16UC1", f, ros::Time(0)));
  const auto mono16_be = graph->a.detect(to_msg(wide, "mono16", f, ros::Time(0), true));
  const auto bgr8 = graph->a.detect(to_msg(bgr, "bgr8", f, ros::Time(0)));
  const auto rgb8 = graph->a.detect(to_msg(rgb, "rgb8", f, ros::Time(0)));
  for (const auto& [name, a] :
       std::vector<std::pair<std::string, jfd3_ros::DetectionArrayConstPtr>>{
           {"mono8", mono8},
           {"mono16", mono16},
           {"16UC1", u16},
           {"mono16 big-endian", mono16_be},
           {"bgr8", bgr8},
           {"rgb8", rgb8}}) {
    ASSERT_TRUE(a) << name << ": no array";
    SCOPED_TRACE(name);
    expect_sane_array(*a, 160, 128, 0.0f);
  }
  // The same pixels, however they were encoded, give the same detections.
  expect_same_detections(*mono16, *u16, "16UC1 vs mono16");
  expect_same_detections(*mono16, *mono16_be, "big-endian vs little-endian mono16");
  expect_same_detections(*bgr8, *rgb8, "rgb8 vs bgr8");
}

// Publishes a bad frame on cam, waits for the diagnostics to count it with `why`, then checks
// the detector still answers a good frame.
void expect_rejected(Camera& cam, const std::string& status_name, const std::string& frame_id,
                     const sensor_msgs::ImagePtr& bad, const std::string& why) {
  const auto before = graph->diagnostics.wait_for(
      status_name, [](const diagnostic_msgs::DiagnosticStatus&) { return true; });
  ASSERT_FALSE(before.name.empty()) << "no diagnostics from " << status_name;
  const double rejected = Diagnostics::number(before, "frames rejected");
  bad->header.stamp = cam.unique_stamp();
  cam.image_pub_.publish(bad);
  const auto after =
      graph->diagnostics.wait_for(status_name, [&](const diagnostic_msgs::DiagnosticStatus& s) {
        return Diagnostics::number(s, "frames rejected") > rejected;
      });
  ASSERT_FALSE(after.name.empty()) << "the bad frame (" << why << ") was not counted";
  EXPECT_NE(Diagnostics::value(after, "last error").find(why), std::string::npos)
      << Diagnostics::value(after, "last error");
  EXPECT_FALSE(cam.wait_for_stamp(bad->header.stamp, 0.0)) << "no array for a rejected frame";
  const auto good = cam.detect(mono8_msg(128, 160, frame_id, ros::Time(0)));
  EXPECT_TRUE(good) << "the detector stopped answering after: " << why;
}

TEST_F(Nodelet, BadFramesAreRejectedAndTheNodeStaysUp) {
  const std::string status = "cam_a/detector: detector";
  const std::string f = "cam_a_optical";
  ASSERT_TRUE(graph->a.detect(mono8_msg(128, 160, f, ros::Time(0))));

  auto yuv = mono8_msg(128, 160, f, ros::Time(0));
  yuv->encoding = "yuv422";
  expect_rejected(graph->a, status, f, yuv, "unsupported encoding 'yuv422'");

  auto empty = mono8_msg(128, 160, f, ros::Time(0));
  empty->width = empty->height = empty->step = 0;
  empty->data.clear();
  expect_rejected(graph->a, status, f, empty, "empty image");

  auto mismatch = mono8_msg(128, 160, f, ros::Time(0));
  mismatch->data.resize(mismatch->data.size() / 2);  // a truncated message
  expect_rejected(graph->a, status, f, mismatch, "data holds");

  auto short_step = mono8_msg(128, 160, f, ros::Time(0));
  short_step->step = 100;
  expect_rejected(graph->a, status, f, short_step, "smaller than a row");

  expect_rejected(graph->a, status, f, mono8_msg(1024, 1280, f, ros::Time(0)), "max_pixels");

  // Not a multiple of 32: refused where the policy is native...
  ASSERT_TRUE(graph->c.wait_for_detector());
  expect_rejected(graph->c, "cam_c/detector: detector", "cam_c_optical",
                  mono8_msg(75, 100, "cam_c_optical", ros::Time(0)), "not a multiple of 32");
  // ... and resized, with boxes back in the frame's pixels, where it is stretch (the default).
  const auto odd = graph->a.detect(mono8_msg(75, 100, f, ros::Time(0)));
  ASSERT_TRUE(odd);
  expect_sane_array(*odd, 100, 75, 0.0f);
}

TEST_F(Nodelet, BearingsMatchAHandComputedRay) {
  const double fx = 200, fy = 210, cx = 79.5, cy = 63.5;
  graph->a.info_pub_.publish(camera_info("cam_a_optical", 160, 128, fx, fy, cx, cy));
  // The info is cached when it arrives; the array says when it is in use.
  jfd3_ros::DetectionArrayConstPtr a;
  const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(kTimeout);
  do {
    a = graph->a.detect(mono8_msg(128, 160, "cam_a_optical", ros::Time(0), 3));
    ASSERT_TRUE(a);
  } while (a->bearing_source != "target" && ros::WallTime::now() < end);
  ASSERT_EQ(a->bearing_source, "target");
  EXPECT_EQ(a->bearing_frame, "gimbal_base");
  ASSERT_FALSE(a->detections.empty());

  const tf2::Matrix3x3 R = parent_from_optical(30 * kDeg, -10 * kDeg);
  for (const auto& d : a->detections) {
    ASSERT_TRUE(d.has_bearing);
    // Box centre (pixel centres at +0.5) -> ray through the pinhole -> gimbal frame.
    const double u = 0.5 * (d.x_min + d.x_max) - 0.5, v = 0.5 * (d.y_min + d.y_max) - 0.5;
    tf2::Vector3 ray((u - cx) / fx, (v - cy) / fy, 1.0);
    const tf2::Vector3 want = (R * ray).normalized();
    EXPECT_NEAR(d.bearing.x, want.x(), 1e-5);
    EXPECT_NEAR(d.bearing.y, want.y(), 1e-5);
    EXPECT_NEAR(d.bearing.z, want.z(), 1e-5);
    EXPECT_NEAR(d.azimuth, std::atan2(want.y(), want.x()), 1e-5);
    EXPECT_NEAR(d.elevation, std::atan2(want.z(), std::hypot(want.x(), want.y())), 1e-5);
  }
  // The optical axis itself would point 30 deg left, 10 deg up.
  const tf2::Vector3 axis = R * tf2::Vector3(0, 0, 1);
  EXPECT_NEAR(std::atan2(axis.y(), axis.x()), 30 * kDeg, 1e-9);
  EXPECT_NEAR(std::atan2(axis.z(), std::hypot(axis.x(), axis.y())), 10 * kDeg, 1e-9);
}

TEST_F(Nodelet, MarkersCarryTheStampAndTargetFrame) {
  std::mutex mutex;
  std::condition_variable cv;
  std::vector<visualization_msgs::MarkerArrayConstPtr> got;
  ros::Subscriber sub = graph->nh.subscribe<visualization_msgs::MarkerArray>(
      "/cam_a/markers", 10, [&](const visualization_msgs::MarkerArrayConstPtr& m) {
        std::lock_guard<std::mutex> lock(mutex);
        got.push_back(m);
        cv.notify_all();
      });
  const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(kTimeout);
  while (sub.getNumPublishers() == 0 && ros::WallTime::now() < end) ros::WallDuration(0.02).sleep();
  graph->a.info_pub_.publish(camera_info("cam_a_optical", 160, 128, 200, 210, 79.5, 63.5));
  auto img = mono8_msg(128, 160, "cam_a_optical", ros::Time(0), 3);
  const auto a = graph->a.detect(img);
  ASSERT_TRUE(a);
  visualization_msgs::MarkerArrayConstPtr mine;
  ASSERT_TRUE(wait_until(mutex, cv, kTimeout, [&] {
    for (const auto& m : got)
      if (!m->markers.empty() && m->markers[0].header.stamp == img->header.stamp) mine = m;
    return mine != nullptr;
  })) << "no markers for the frame";
  ASSERT_FALSE(mine->markers.empty());
  EXPECT_EQ(mine->markers[0].action, visualization_msgs::Marker::DELETEALL);
  size_t arrows = 0;
  for (const auto& m : mine->markers) {
    EXPECT_EQ(m.header.stamp, img->header.stamp);
    if (m.action != visualization_msgs::Marker::ADD || m.type != visualization_msgs::Marker::ARROW)
      continue;
    ++arrows;
    EXPECT_EQ(m.header.frame_id, a->bearing_frame);
    ASSERT_EQ(m.points.size(), 2u);
    if (a->bearing_source == "target") {  // rays start at the camera
      EXPECT_NEAR(m.points[0].x, 0.1, 1e-9);
      EXPECT_NEAR(m.points[0].z, 0.3, 1e-9);
    }
    EXPECT_GT(m.lifetime.toSec(), 0.0);
  }
  EXPECT_EQ(arrows, a->detections.size());
}

TEST_F(Nodelet, MissingTransformFallsBackToTheCameraFrame) {
  ASSERT_TRUE(graph->c.wait_for_detector());
  const double fx = 150, fy = 150, cx = 79.5, cy = 63.5;
  graph->c.info_pub_.publish(camera_info("cam_c_optical", 160, 128, fx, fy, cx, cy));
  jfd3_ros::DetectionArrayConstPtr a;
  const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(kTimeout);
  do {
    a = graph->c.detect(mono8_msg(128, 160, "cam_c_optical", ros::Time(0), 3));
    ASSERT_TRUE(a);
  } while (a->bearing_source == "none" && ros::WallTime::now() < end);
  EXPECT_EQ(a->bearing_source, "camera") << "target_frame missing_frame has no transform";
  EXPECT_EQ(a->bearing_frame, "cam_c_optical");
  for (const auto& d : a->detections) {
    ASSERT_TRUE(d.has_bearing);
    const double x = (0.5 * (d.x_min + d.x_max) - 0.5 - cx) / fx;
    const double y = (0.5 * (d.y_min + d.y_max) - 0.5 - cy) / fy;
    const double n = std::sqrt(x * x + y * y + 1);
    EXPECT_NEAR(d.bearing.x, x / n, 1e-5);
    EXPECT_NEAR(d.bearing.y, y / n, 1e-5);
    EXPECT_NEAR(d.bearing.z, 1 / n, 1e-5);
    EXPECT_NEAR(d.azimuth, std::atan2(-x, 1.0), 1e-5);  // optical axes mapped to body axes
    EXPECT_NEAR(d.elevation, std::atan2(-y, std::hypot(x, 1.0)), 1e-5);
  }
  const auto s = graph->diagnostics.wait_for(
      "cam_c/detector: detector", [](const diagnostic_msgs::DiagnosticStatus& st) {
        return st.message.find("bearings in the camera frame") != std::string::npos;
      });
  EXPECT_FALSE(s.name.empty()) << "the diagnostics should say the bearings fell back";
  EXPECT_EQ(s.level, diagnostic_msgs::DiagnosticStatus::WARN);
  EXPECT_NE(Diagnostics::value(s, "bearings note").find("missing_frame"), std::string::npos);
}

TEST_F(Nodelet, LazyModeSubscribesOnlyWhileAnOutputIsUsed) {
  Camera& l = graph->l;
  // Loaded (its diagnostics say so) but not subscribed, as nothing listens to its outputs.
  const auto idle = graph->diagnostics.wait_for(
      "cam_l/detector: detector", [](const diagnostic_msgs::DiagnosticStatus&) { return true; },
      60.0);
  ASSERT_FALSE(idle.name.empty());
  EXPECT_EQ(l.image_pub_.getNumSubscribers(), 0u);
  l.subscribe_detections(graph->nh);
  ASSERT_TRUE(l.wait_for_detector()) << "subscribing to detections should subscribe the image";
  const auto a = l.detect(mono8_msg(128, 160, "cam_l_optical", ros::Time(0)));
  ASSERT_TRUE(a);
  EXPECT_EQ(a->bearing_source, "none") << "no camera_info was ever published on cam_l";
  EXPECT_EQ(a->bearing_frame, "");
  for (const auto& d : a->detections) EXPECT_FALSE(d.has_bearing);
  l.unsubscribe_detections();
  const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(kTimeout);
  while (l.image_pub_.getNumSubscribers() > 0 && ros::WallTime::now() < end)
    ros::WallDuration(0.02).sleep();
  EXPECT_EQ(l.image_pub_.getNumSubscribers(), 0u) << "the image should be dropped again";
}

TEST_F(Nodelet, DetectionImageHasTheImageHeader) {
  std::mutex mutex;
  std::condition_variable cv;
  std::vector<sensor_msgs::ImageConstPtr> got;
  ros::Subscriber sub = graph->nh.subscribe<sensor_msgs::Image>(
      "/cam_a/detection_image", 10, [&](const sensor_msgs::ImageConstPtr& m) {
        std::lock_guard<std::mutex> lock(mutex);
        got.push_back(m);
        cv.notify_all();
      });
  const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(kTimeout);
  while (sub.getNumPublishers() == 0 && ros::WallTime::now() < end) ros::WallDuration(0.02).sleep();
  cv::Mat wide;
  scene8(128, 160, 5).convertTo(wide, CV_16UC1, 40.0, 3000.0);
  auto img = to_msg(wide, "mono16", "cam_a_optical", graph->a.unique_stamp());
  ASSERT_TRUE(graph->a.detect(img));
  sensor_msgs::ImageConstPtr mine;
  ASSERT_TRUE(wait_until(mutex, cv, kTimeout, [&] {
    for (const auto& m : got)
      if (m->header.stamp == img->header.stamp) mine = m;
    return mine != nullptr;
  })) << "no detection_image for the frame";
  EXPECT_EQ(mine->header.frame_id, "cam_a_optical");
  EXPECT_EQ(mine->encoding, "bgr8");
  EXPECT_EQ(mine->width, 160u);
  EXPECT_EQ(mine->height, 128u);
}

TEST_F(Nodelet, DiagnosticsCarryTheLatencyFields) {
  ASSERT_TRUE(graph->a.detect(mono8_msg(128, 160, "cam_a_optical", ros::Time(0))));
  const auto s = graph->diagnostics.wait_for(
      "cam_a/detector: detector", [](const diagnostic_msgs::DiagnosticStatus& st) {
        return Diagnostics::number(st, "frames processed") > 0;
      });
  ASSERT_FALSE(s.name.empty()) << "no diagnostics named after the nodelet";
  for (const char* stage : {"preprocess", "fdd", "stem_fsgm", "backbone", "encoder", "decoder",
                            "postprocess", "processing", "queue_wait", "stamp_to_publish"}) {
    for (const char* q : {" p50 [ms]", " p95 [ms]", " max [ms]"})
      EXPECT_EQ(Diagnostics::value(s, stage + std::string(q)).rfind("<missing", 0),
                std::string::npos)
          << stage << q;
  }
  EXPECT_GT(Diagnostics::number(s, "processing p50 [ms]"), 0.0);
  EXPECT_GE(Diagnostics::number(s, "processing max [ms]"),
            Diagnostics::number(s, "processing p95 [ms]"));
  EXPECT_GE(Diagnostics::number(s, "processing p95 [ms]"),
            Diagnostics::number(s, "processing p50 [ms]"));
  for (const char* key :
       {"input rate [Hz]", "output rate [Hz]", "frames dropped", "frames received",
        "frames rejected", "last error", "model", "model arch", "model classes", "model input size",
        "threads", "precision", "bearings", "image topic"})
    EXPECT_EQ(Diagnostics::value(s, key).rfind("<missing", 0), std::string::npos) << key;
  EXPECT_EQ(Diagnostics::value(s, "threads"), "2");
  EXPECT_EQ(Diagnostics::value(s, "precision"), "fp32");
  EXPECT_EQ(Diagnostics::value(s, "image topic"), "/cam_a/image_raw");
  // The standard topic diagnostics: rates and the stamp delay of the output.
  const auto out =
      graph->diagnostics.wait_for("cam_a/detector: detections topic status",
                                  [](const diagnostic_msgs::DiagnosticStatus&) { return true; });
  ASSERT_FALSE(out.name.empty());
  std::string keys;
  bool has_delay = false;
  for (const auto& kv : out.values) {
    keys += kv.key + "; ";
    has_delay = has_delay || kv.key.find("imestamp delay") != std::string::npos;
  }
  EXPECT_TRUE(has_delay) << "TimeStampStatus reports the stamp delay; keys: " << keys;
  const auto in =
      graph->diagnostics.wait_for("cam_a/detector: image topic status",
                                  [](const diagnostic_msgs::DiagnosticStatus&) { return true; });
  EXPECT_FALSE(in.name.empty());
}

TEST_F(Nodelet, FramesFasterThanProcessingAreDroppedNotQueued) {
  Camera& a = graph->a;
  const std::string status = "cam_a/detector: detector";
  const std::string f = "cam_a_optical";
  // The first frame of a size prepares the model for it: at 640x512 that took over 30 s on the
  // shared machine at load 12 (nice 10), hence the longer wait.
  const auto probe = a.detect(mono8_msg(512, 640, f, ros::Time(0)), 120.0);
  ASSERT_TRUE(probe);
  // Idle: every frame received is accounted for, and every array we got is counted.
  auto idle = [&](const diagnostic_msgs::DiagnosticStatus& s) {
    const double received = Diagnostics::number(s, "frames received");
    return received == Diagnostics::number(s, "frames processed") +
                           Diagnostics::number(s, "frames dropped") +
                           Diagnostics::number(s, "frames rejected") &&
           Diagnostics::number(s, "frames processed") == static_cast<double>(a.arrays().size());
  };
  const auto base = graph->diagnostics.wait_for(status, idle);
  ASSERT_FALSE(base.name.empty()) << "cam_a never reported an idle state";

  // 60 frames at 100 Hz: far faster than a 640x512 frame is processed on a CPU.
  const int n = 60;
  std::vector<sensor_msgs::ImagePtr> frames;
  for (int i = 0; i < n; ++i) frames.push_back(mono8_msg(512, 640, f, ros::Time(0), 100 + i % 4));
  std::set<ros::Time> sent;
  ros::WallRate rate(100);
  for (auto& img : frames) {
    img->header.stamp = a.unique_stamp();
    sent.insert(img->header.stamp);
    a.image_pub_.publish(img);
    rate.sleep();
  }
  // The newest frame is always processed: nothing replaces it.
  const auto last = a.wait_for_stamp(frames.back()->header.stamp, 60.0);
  ASSERT_TRUE(last) << "the last frame of the burst was never processed";
  const auto after =
      graph->diagnostics.wait_for(status, [&](const diagnostic_msgs::DiagnosticStatus& s) {
        return idle(s) && Diagnostics::number(s, "frames received") >
                              Diagnostics::number(base, "frames received");
      });
  ASSERT_FALSE(after.name.empty());

  std::vector<jfd3_ros::DetectionArrayConstPtr> burst;
  for (const auto& arr : a.arrays())
    if (sent.count(arr->header.stamp)) burst.push_back(arr);
  auto delta = [&](const char* key) {
    return Diagnostics::number(after, key) - Diagnostics::number(base, key);
  };
  const double received = delta("frames received"), processed = delta("frames processed"),
               dropped = delta("frames dropped");
  std::printf("burst of %d frames at 100 Hz: %.0f received, %.0f processed, %.0f dropped\n", n,
              received, processed, dropped);
  EXPECT_EQ(processed, static_cast<double>(burst.size()));
  EXPECT_EQ(received, processed + dropped) << "every frame is processed or counted as dropped";
  EXPECT_LE(received, n);
  // roscpp's own queue of 1 may lose a frame or two on a loaded CPU before the callback
  // runs (those are not counted); a blocking callback would lose nearly all of them.
  EXPECT_GE(received, n / 2.0) << "the callback should take most frames";
  EXPECT_GT(dropped, 0);
  EXPECT_LT(processed, n / 2.0);
  EXPECT_EQ(last->frames_dropped - probe->frames_dropped, static_cast<uint32_t>(dropped));
  // Not queued: no frame waited longer than about one processing time in the slot.
  float max_processing = 0;
  for (const auto& arr : burst) max_processing = std::max(max_processing, arr->processing_ms);
  for (const auto& arr : burst)
    EXPECT_LT(arr->queue_wait_ms, 2.0f * max_processing + 50.0f) << "a frame sat in a queue";
}

TEST_F(Nodelet, DynamicReconfigureRefusesOutOfRangeValues) {
  const std::string service = "/cam_a/detector/set_parameters";
  ASSERT_TRUE(ros::service::waitForService(service, ros::Duration(kTimeout)));
  auto set = [&](const std::string& name, double value) {
    dynamic_reconfigure::Reconfigure srv;
    dynamic_reconfigure::DoubleParameter p;
    p.name = name;
    p.value = value;
    srv.request.config.doubles.push_back(p);
    EXPECT_TRUE(ros::service::call(service, srv));
    for (const auto& d : srv.response.config.doubles)
      if (d.name == name) return d.value;
    return std::nan("");
  };
  EXPECT_EQ(set("score_threshold", 1.5), 0.0) << "out of range: the previous value stays";
  EXPECT_EQ(set("score_threshold", -0.2), 0.0);
  EXPECT_EQ(set("stretch_low_percent", 99.95), 1.0) << "low must stay below high (99.9)";
  EXPECT_NEAR(set("score_threshold", 0.999), 0.999, 1e-12);
  const auto a = graph->a.detect(mono8_msg(128, 160, "cam_a_optical", ros::Time(0)));
  ASSERT_TRUE(a);
  for (const auto& d : a->detections) EXPECT_GE(d.score, 0.999f) << "the new threshold applies";
  EXPECT_EQ(set("score_threshold", 0.0), 0.0);
  const auto b = graph->a.detect(mono8_msg(128, 160, "cam_a_optical", ros::Time(0)));
  ASSERT_TRUE(b);
  EXPECT_FALSE(b->detections.empty());

  // nms_iou: refused at 1 (an IoU never exceeds it); a value in range is what the detector then
  // runs with (its diagnostics say so; what NMS does to boxes is test_detector's).
  EXPECT_EQ(set("nms_iou", 1.0), 0.5) << "out of range: the default 0.5 stays";
  EXPECT_NEAR(set("nms_iou", 0.3), 0.3, 1e-12);
  ASSERT_TRUE(graph->a.detect(mono8_msg(128, 160, "cam_a_optical", ros::Time(0))));
  const auto s = graph->diagnostics.wait_for(
      "cam_a/detector: detector", [](const diagnostic_msgs::DiagnosticStatus& st) {
        return std::fabs(Diagnostics::number(st, "nms iou") - 0.3) < 1e-9;
      });
  EXPECT_FALSE(s.name.empty()) << "the diagnostics never showed nms iou 0.3";
  EXPECT_EQ(set("nms_iou", 0.5), 0.5);
}

TEST_F(Nodelet, MissingModelIsAnErrorDiagnosticNotACrash) {
  const auto s = graph->diagnostics.wait_for(
      "cam_x/detector: detector", [](const diagnostic_msgs::DiagnosticStatus&) { return true; },
      60.0);
  ASSERT_FALSE(s.name.empty()) << "the nodelet without a model should still report";
  EXPECT_EQ(s.level, diagnostic_msgs::DiagnosticStatus::ERROR);
  EXPECT_NE(s.message.find("model not loaded"), std::string::npos) << s.message;
  EXPECT_EQ(Diagnostics::value(s, "model"), "/nonexistent/jfd3_missing.safetensors");
  EXPECT_NE(Diagnostics::value(s, "last error").find("jfd3_missing"), std::string::npos)
      << "the reason names the file: " << Diagnostics::value(s, "last error");
  EXPECT_EQ(graph->x.image_pub_.getNumSubscribers(), 0u) << "no model, no subscription";
  // The manager and its other nodelets are unaffected.
  EXPECT_TRUE(graph->a.detect(mono8_msg(128, 160, "cam_a_optical", ros::Time(0))));
}

// ----- detector_node.test --------------------------------------------------------------------

TEST(Node, RunsStandaloneAndPublishes) {
  ros::NodeHandle nh;
  Diagnostics diagnostics(nh);
  Camera cam(nh, "/cam_n");
  ASSERT_TRUE(cam.wait_for_detector()) << "the detector executable never subscribed";
  auto img = mono8_msg(128, 160, "cam_n_optical", ros::Time(0));
  const auto a = cam.detect(img);
  ASSERT_TRUE(a);
  EXPECT_EQ(a->header.stamp, img->header.stamp);
  EXPECT_EQ(a->header.frame_id, "cam_n_optical");
  expect_sane_array(*a, 160, 128, 0.0f);
  const auto s = diagnostics.wait_for("cam_n/detector: detector",
                                      [](const diagnostic_msgs::DiagnosticStatus& st) {
                                        return Diagnostics::number(st, "frames processed") > 0;
                                      });
  EXPECT_FALSE(s.name.empty()) << "diagnostics are named after the node";
}

// ----- bag.test --------------------------------------------------------------------------------

TEST(Bag, LaunchPlaysTheBagThroughTheDetector) {
  ros::NodeHandle nh;
  bool sim = false;
  ASSERT_TRUE(nh.getParam("/use_sim_time", sim));
  EXPECT_TRUE(sim) << "bag.launch sets /use_sim_time";
  std::mutex mutex;
  std::condition_variable cv;
  std::vector<jfd3_ros::DetectionArrayConstPtr> arrays;
  std::vector<ros::Time> image_stamps;
  ros::WallTime last_array;
  ros::Subscriber det = nh.subscribe<jfd3_ros::DetectionArray>(
      "/camera/detections", 100, [&](const jfd3_ros::DetectionArrayConstPtr& m) {
        std::lock_guard<std::mutex> lock(mutex);
        arrays.push_back(m);
        last_array = ros::WallTime::now();
        cv.notify_all();
      });
  ros::Subscriber img = nh.subscribe<sensor_msgs::Image>("/camera/image_raw", 100,
                                                         [&](const sensor_msgs::ImageConstPtr& m) {
                                                           std::lock_guard<std::mutex> lock(mutex);
                                                           image_stamps.push_back(m->header.stamp);
                                                         });
  // The bag: 12 mono16 frames at 4 Hz from t = 1600000000 s (CMakeLists.txt).
  const int frames = 12;
  const ros::Time t0(1600000000.0), t_last = t0 + ros::Duration((frames - 1) / 4.0);
  ASSERT_TRUE(wait_until(mutex, cv, 120.0, [&] {
    return !arrays.empty() && arrays.back()->header.stamp == t_last;
  })) << "the bag's last frame never came out of the detector";
  std::lock_guard<std::mutex> lock(mutex);
  EXPECT_GE(arrays.size(), static_cast<size_t>(frames / 2));
  for (const auto& a : arrays) {
    const double k = (a->header.stamp - t0).toSec() * 4.0;
    EXPECT_NEAR(k, std::round(k), 1e-6) << "stamps are the bag's image stamps";
    EXPECT_EQ(a->header.frame_id, "camera_optical_frame");
    EXPECT_EQ(a->image_width, 320u);
    EXPECT_EQ(a->image_height, 256u);
    EXPECT_EQ(a->bearing_source, "target") << "the bag carries camera_info and /tf_static";
    EXPECT_EQ(a->bearing_frame, "base_link");
    // On the bag's clock the latency is small; rosbag's /clock ticks at 100 Hz and may trail
    // the image it plays by a tick, so slightly negative values are the clock's resolution.
    EXPECT_GT(a->stamp_to_publish_ms, -50.0f);
    EXPECT_LT(a->stamp_to_publish_ms, 5000.0f);
    for (const auto& d : a->detections) EXPECT_TRUE(d.has_bearing);
  }
  // The gimbal of the bag looks 30 deg left: every bearing is left of base_link's x axis.
  size_t dets = 0;
  for (const auto& a : arrays)
    for (const auto& d : a->detections) {
      EXPECT_GT(d.azimuth, 0.0f);
      ++dets;
    }
  EXPECT_GT(dets, 0u);
}

// ----- measure_latency.test (by hand, not part of the suite) -----------------------------------

// A camera-like stream into the detector: WxH mono8 frames stamped with the wall clock as they
// are published at ~rate for ~duration seconds. Prints stamp-to-publish latency, processing time
// and the drop count. Run: rostest jfd3_ros measure_latency.test model:=...
TEST(Measure, StreamLatencyAndDrops) {
  ros::NodeHandle nh, pnh("~");
  int w = 640, h = 512;
  double hz = 30.0, duration = 20.0;
  pnh.param("width", w, w);
  pnh.param("height", h, h);
  pnh.param("rate", hz, hz);
  pnh.param("duration", duration, duration);
  Camera cam(nh, "/camera");
  ASSERT_TRUE(cam.wait_for_detector());
  // Warm-up: the first frame of a size prepares the model for it.
  ASSERT_TRUE(cam.detect(mono8_msg(h, w, "camera_optical_frame", ros::Time(0)), 60.0));
  const size_t warm = cam.arrays().size();
  const uint32_t dropped_before = cam.arrays().back()->frames_dropped;
  std::vector<sensor_msgs::ImagePtr> pool;
  for (int i = 0; i < 8; ++i)
    pool.push_back(mono8_msg(h, w, "camera_optical_frame", ros::Time(0), 10 + i));
  ros::WallRate rate(hz);
  const ros::WallTime end = ros::WallTime::now() + ros::WallDuration(duration);
  int published = 0;
  ros::Time last;
  while (ros::WallTime::now() < end && ros::ok()) {
    // A fresh message per frame: a published message must not be changed afterwards.
    auto img = boost::make_shared<sensor_msgs::Image>(*pool[published % pool.size()]);
    img->header.stamp = last = cam.unique_stamp();
    cam.image_pub_.publish(img);
    ++published;
    rate.sleep();
  }
  ASSERT_TRUE(cam.wait_for_stamp(last, 60.0));
  const auto all = cam.arrays();
  std::vector<float> latency, processing, wait;
  double stages[7] = {0, 0, 0, 0, 0, 0, 0};
  for (size_t i = warm; i < all.size(); ++i) {
    const auto& a = *all[i];
    latency.push_back(a.stamp_to_publish_ms);
    processing.push_back(a.processing_ms);
    wait.push_back(a.queue_wait_ms);
    const float st[7] = {a.preprocess_ms, a.fdd_ms,     a.stem_fsgm_ms,  a.backbone_ms,
                         a.encoder_ms,    a.decoder_ms, a.postprocess_ms};
    for (int k = 0; k < 7; ++k) stages[k] += st[k];
  }
  auto q = [](std::vector<float> v, double p) {
    std::sort(v.begin(), v.end());
    const size_t rank = std::max<size_t>(1, static_cast<size_t>(std::ceil(p * v.size())));
    return v[rank - 1];
  };
  const size_t n = processing.size();
  ASSERT_GT(n, 0u);
  const uint32_t dropped = all.back()->frames_dropped - dropped_before;
  std::printf(
      "\n%dx%d mono8 at %.1f Hz for %.0f s: %d published, %zu processed, %u dropped "
      "(%.1f %%)\n",
      w, h, hz, duration, published, n, dropped, 100.0 * dropped / published);
  std::printf("  stamp to publish  p50 %.1f  p95 %.1f  max %.1f ms\n", q(latency, 0.5),
              q(latency, 0.95), q(latency, 1.0));
  std::printf("  processing        p50 %.1f  p95 %.1f  max %.1f ms\n", q(processing, 0.5),
              q(processing, 0.95), q(processing, 1.0));
  std::printf("  queue wait        p50 %.1f  p95 %.1f  max %.1f ms\n", q(wait, 0.5), q(wait, 0.95),
              q(wait, 1.0));
  const char* names[7] = {"preprocess", "fdd",     "stem_fsgm",  "backbone",
                          "encoder",    "decoder", "postprocess"};
  std::printf("  mean per stage   ");
  for (int k = 0; k < 7; ++k) std::printf(" %s %.1f", names[k], stages[k] / n);
  std::printf(" ms\n\n");
}

}  // namespace

int main(int argc, char** argv) {
  testing::InitGoogleTest(&argc, argv);
  ros::init(argc, argv, "test_ros_detector");
  ros::NodeHandle nh;  // keeps the node alive across tests
  ros::AsyncSpinner spinner(2);
  spinner.start();
  const int rc = RUN_ALL_TESTS();
  spinner.stop();
  ros::shutdown();
  return rc;
}
