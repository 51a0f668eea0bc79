// `rosrun jfd3_ros detection_monitor`: prints one line per jfd3_ros/DetectionArray and, when the
// stream ends, a summary (frames in and processed, dropped, detections per class, processing
// time and stamp-to-publish latency p50/p95/max). demo.launch runs it headless over the bundled
// bag; it also measures a live stream: `rosrun jfd3_ros detection_monitor __ns:=/camera`.
//
// Topics (relative): detections (and image, to count the frames offered, unless
// ~count_input is false). Parameters: ~idle_timeout [s, wall clock] ends the run once arrays
// stop coming (default 4), ~startup_timeout [s] gives up when none ever comes (default 120),
// ~quiet (no per-frame lines), ~model (when given and missing, say what to pass and exit 1:
// the demo's check that a model exists).
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <map>
#include <mutex>
#include <string>

#include <ros/ros.h>
#include <sensor_msgs/Image.h>

#include "jfd3_ros/DetectionArray.h"
#include "jfd3_ros/latency_stats.h"

namespace {

constexpr double kRadToDeg = 180.0 / M_PI;

class Monitor {
 public:
  explicit Monitor(ros::NodeHandle& nh, ros::NodeHandle& pnh) {
    pnh.param("quiet", quiet_, false);
    bool count_input = true;
    pnh.param("count_input", count_input, true);
    detections_ = nh.subscribe("detections", 10, &Monitor::on_array, this);
    if (count_input) images_ = nh.subscribe("image", 1, &Monitor::on_image, this);
    topic_ = detections_.getTopic();
  }

  void on_image(const sensor_msgs::ImageConstPtr&) {
    std::lock_guard<std::mutex> lock(mutex_);
    ++images_seen_;
  }

  void on_array(const jfd3_ros::DetectionArrayConstPtr& msg) {
    std::lock_guard<std::mutex> lock(mutex_);
    last_array_ = ros::WallTime::now();
    ++frames_;
    processing_.add(msg->processing_ms);
    latency_.add(msg->stamp_to_publish_ms);
    queue_wait_.add(msg->queue_wait_ms);
    dropped_ = msg->frames_dropped;
    if (frames_ == 1) first_dropped_ = msg->frames_dropped;
    if (!msg->detections.empty()) ++frames_with_detections_;
    for (const auto& d : msg->detections) {
      ++per_class_[d.class_name];
      best_score_ = std::max(best_score_, static_cast<double>(d.score));
    }
    bearing_sources_[msg->bearing_source.empty() ? "none" : msg->bearing_source]++;
    width_ = msg->image_width;
    height_ = msg->image_height;
    if (quiet_) return;
    char best[160] = "";
    if (!msg->detections.empty()) {
      const auto& d = msg->detections.front();
      int n = std::snprintf(best, sizeof(best), "  best %s %.2f [%.0f %.0f %.0f %.0f]",
                            d.class_name.c_str(), d.score, d.x_min, d.y_min, d.x_max, d.y_max);
      if (d.has_bearing && n > 0 && n < static_cast<int>(sizeof(best)))
        std::snprintf(best + n, sizeof(best) - n, " az %+.1f el %+.1f deg", d.azimuth * kRadToDeg,
                      d.elevation * kRadToDeg);
    }
    std::printf(
        "frame %4lu  stamp %.3f  %ux%u  %2zu det%s  proc %6.1f ms  wait %5.1f ms  "
        "latency %6.1f ms  dropped %u\n",
        static_cast<unsigned long>(frames_), msg->header.stamp.toSec(), msg->image_width,
        msg->image_height, msg->detections.size(), best, msg->processing_ms, msg->queue_wait_ms,
        msg->stamp_to_publish_ms, msg->frames_dropped);
    std::fflush(stdout);
  }

  // true once the stream has ended (or never started within the startup timeout).
  bool finished(double idle_timeout, double startup_timeout, const ros::WallTime& start) {
    std::lock_guard<std::mutex> lock(mutex_);
    const ros::WallTime now = ros::WallTime::now();
    if (frames_ == 0) return (now - start).toSec() > startup_timeout;
    return (now - last_array_).toSec() > idle_timeout;
  }

  int summary() {
    std::lock_guard<std::mutex> lock(mutex_);
    if (frames_ == 0) {
      std::printf(
          "summary: no detection array received on %s. Is the detector running (see its "
          "log above) and the image topic right?\n",
          topic_.c_str());
      std::fflush(stdout);
      return 1;
    }
    std::string classes;
    for (const auto& kv : per_class_)
      classes += (classes.empty() ? "" : ", ") + kv.first + " " + std::to_string(kv.second);
    std::string sources;
    for (const auto& kv : bearing_sources_)
      sources += (sources.empty() ? "" : ", ") + kv.first + " " + std::to_string(kv.second);
    const jfd3_ros::WindowSummary p = processing_.summary(), l = latency_.summary(),
                                  q = queue_wait_.summary();
    std::printf("summary (%s, %ux%u):\n", topic_.c_str(), width_, height_);
    if (images_.getTopic().empty())
      std::printf("  frames processed   %lu\n", static_cast<unsigned long>(frames_));
    else
      std::printf("  frames offered     %lu on %s\n  frames processed   %lu\n",
                  static_cast<unsigned long>(images_seen_), images_.getTopic().c_str(),
                  static_cast<unsigned long>(frames_));
    std::printf("  frames dropped     %u (latest-frame slot, during this run)\n",
                dropped_ - first_dropped_);
    std::printf("  with detections    %lu frames; detections: %s; best score %.3f\n",
                static_cast<unsigned long>(frames_with_detections_),
                classes.empty() ? "none" : classes.c_str(), best_score_);
    std::printf("  bearings           %s\n", sources.c_str());
    std::printf("  processing         %s\n", jfd3_ros::format_summary(p).c_str());
    std::printf("  queue wait         %s\n", jfd3_ros::format_summary(q).c_str());
    std::printf("  stamp to publish   %s\n", jfd3_ros::format_summary(l).c_str());
    std::fflush(stdout);
    return 0;
  }

 private:
  std::mutex mutex_;
  ros::Subscriber detections_, images_;
  std::string topic_;
  bool quiet_ = false;
  uint64_t frames_ = 0, frames_with_detections_ = 0, images_seen_ = 0;
  uint32_t dropped_ = 0, first_dropped_ = 0;
  uint32_t width_ = 0, height_ = 0;
  double best_score_ = 0;
  std::map<std::string, uint64_t> per_class_, bearing_sources_;
  jfd3_ros::RollingWindow processing_{100000}, latency_{100000}, queue_wait_{100000};
  ros::WallTime last_array_;
};

}  // namespace

int main(int argc, char** argv) {
  ros::init(argc, argv, "detection_monitor");
  ros::NodeHandle nh, pnh("~");
  std::string model;
  pnh.param<std::string>("model", model, "");
  if (!model.empty() && !std::ifstream(model).good()) {
    std::fprintf(stderr,
                 "\nNo model at %s.\nNo trained model ships in models/ yet: pass one with "
                 "model:=/path/to/model.safetensors.\n",
                 model.c_str());
#ifdef JFD3_REFERENCE_MODEL
    // The fixed-seed random weights the tests use: the whole path runs, the boxes mean nothing.
    std::fprintf(stderr,
                 "To try the pipeline with the random reference weights (boxes are meaningless):\n"
                 "  model:=%s\n%s",
                 JFD3_REFERENCE_MODEL,
                 std::ifstream(JFD3_REFERENCE_MODEL).good()
                     ? ""
                     : "(build them first: catkin_make jfd3_golden)\n");
#endif
    std::fprintf(stderr, "\n");
    return 1;
  }
  double idle_timeout = 4.0, startup_timeout = 120.0;
  pnh.param("idle_timeout", idle_timeout, idle_timeout);
  pnh.param("startup_timeout", startup_timeout, startup_timeout);

  Monitor monitor(nh, pnh);
  ros::AsyncSpinner spinner(1);
  spinner.start();
  const ros::WallTime start = ros::WallTime::now();
  while (ros::ok() && !monitor.finished(idle_timeout, startup_timeout, start))
    ros::WallDuration(0.1).sleep();
  const int rc = monitor.summary();
  ros::shutdown();
  return rc;
}
