// jfd3_ros/Detector: the JFD3 engine on a camera's image stream (docs/ros.md; issue 4).
//
// In (relative to the nodelet's namespace): image, and camera_info beside it (the image topic's
// sibling, as image_transport names it). Out: detections (jfd3_ros/DetectionArray, one per
// processed frame, empty or not, header = the image's), detection_image (bgr8, same header,
// built only while subscribed), markers (bearing arrows and labels), /diagnostics.
//
// Threads and what each lock protects:
//   The nodelet's own callback queue (getNodeHandle/getPrivateNodeHandle, one thread) runs the
//   image and camera_info callbacks, the dynamic_reconfigure server, the lazy-mode connect
//   callbacks and the diagnostics timer. worker_ takes the newest frame and does all the work.
//   slot_mutex_     the latest-frame slot, stop_, and the received/dropped counters. The image
//                   callback holds it only to swap one pointer, so it never waits on detection.
//   info_mutex_     the cached camera_info.
//   config_mutex_   runtime_ (the runtime-tunable parameters); shared with the reconfigure
//                   server, which holds it while calling reconfigure_cb (image_proc's pattern).
//   stats_mutex_    everything the worker reports to the diagnostics: counters, timing windows,
//                   last error, bearing state.
//   connect_mutex_  (un)subscribing the image in lazy mode, held across advertise().
// The detector itself is touched by the worker only (it is not thread-safe); runtime changes
// reach it through runtime_ and runtime_changed_.
#include <algorithm>
#include <condition_variable>
#include <cstdio>
#include <limits>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <cv_bridge/cv_bridge.h>
#include <diagnostic_updater/diagnostic_updater.h>
#include <diagnostic_updater/publisher.h>
#include <dynamic_reconfigure/server.h>
#include <geometry_msgs/Vector3Stamped.h>
#include <image_transport/camera_common.h>
#include <image_transport/image_transport.h>
#include <nodelet/nodelet.h>
#include <ros/ros.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <tf2_geometry_msgs/tf2_geometry_msgs.h>
#include <tf2_ros/buffer.h>
#include <tf2_ros/transform_listener.h>
#include <visualization_msgs/MarkerArray.h>
#include <boost/make_shared.hpp>
#include <boost/thread/recursive_mutex.hpp>
#include <opencv2/imgproc.hpp>
#include <pluginlib/class_list_macros.hpp>

#include "jfd3/detector.h"
#include "jfd3/error.h"
#include "jfd3_ros/DetectionArray.h"
#include "jfd3_ros/DetectorConfig.h"
#include "jfd3_ros/bearing.h"
#include "jfd3_ros/frame_conversion.h"
#include "jfd3_ros/latency_stats.h"
#include "jfd3_ros/parameters.h"

namespace jfd3_ros {
namespace {

// The stages of DetectionArray's timing fields, in message order, plus the nodelet's own.
enum Timing {
  kPreprocess,
  kFdd,
  kStemFsgm,
  kBackbone,
  kEncoder,
  kDecoder,
  kPostprocess,
  kProcessing,
  kQueueWait,
  kStampToPublish,
  kNumTimings
};
const char* const kTimingNames[kNumTimings] = {
    "preprocess", "fdd",         "stem_fsgm",  "backbone",   "encoder",
    "decoder",    "postprocess", "processing", "queue_wait", "stamp_to_publish"};

// A value from the parameter server, or `value` unchanged when absent. A present value of the
// wrong type is reported rather than silently ignored.
template <typename T>
void read_param(const ros::NodeHandle& pnh, const std::string& name, T& value,
                std::vector<std::string>& problems) {
  if (!pnh.hasParam(name)) return;
  if (!pnh.getParam(name, value))
    problems.push_back("~" + name + " has the wrong type; using its default");
}

void read_param(const ros::NodeHandle& pnh, const std::string& name, double& value,
                std::vector<std::string>& problems) {
  if (!pnh.hasParam(name)) return;
  if (pnh.getParam(name, value)) return;
  int as_int = 0;  // "score_threshold: 1" is a double for anyone writing YAML by hand
  if (pnh.getParam(name, as_int)) {
    value = as_int;
    return;
  }
  problems.push_back("~" + name + " has the wrong type; using its default");
}

}  // namespace

class DetectorNodelet : public nodelet::Nodelet {
 public:
  ~DetectorNodelet() override;

 private:
  // A frame waiting in the latest-frame slot.
  struct Frame {
    sensor_msgs::ImageConstPtr msg;
    ros::WallTime arrival;
  };
  // The runtime-tunable parameters, as the worker applies them.
  struct Runtime {
    double score_threshold, stretch_low_percent, stretch_high_percent;
    int max_detections;
    double nms_iou;
    bool publish_detection_image, publish_markers;
  };
  // Where this frame's bearings are expressed, and how to get there from the optical frame.
  struct BearingState {
    std::string source = "none";  // "target" | "camera" | "none" (DetectionArray.bearing_source)
    std::string frame;            // empty when source is "none"
    std::string note;             // why it is not "target", for the diagnostics
    geometry_msgs::TransformStamped to_target;  // valid when source is "target"
  };

  void onInit() override;
  void read_params();
  void advertise_and_subscribe();
  void start_diagnostics();
  void connect_cb();
  void subscribe();
  void image_cb(const sensor_msgs::ImageConstPtr& msg);
  void info_cb(const sensor_msgs::CameraInfoConstPtr& msg);
  void reconfigure_cb(DetectorConfig& config, uint32_t level);

  void worker_loop();
  void process(const Frame& frame, uint32_t dropped);
  void apply_runtime(Runtime* out);
  BearingState bearing_state(const sensor_msgs::Image& img, bool wait);
  bool wait_for_transform(const std::string& source, const ros::Time& stamp, std::string* why);
  void fill_bearings(const sensor_msgs::Image& img, std::vector<Detection>& dets,
                     BearingState* state);
  void publish_markers(const std_msgs::Header& header, const std::vector<Detection>& dets,
                       const BearingState& state);
  void publish_detection_image(const std_msgs::Header& header, const cv::Mat& full,
                               const std::vector<Detection>& dets, const Runtime& rt);
  void reject(const sensor_msgs::Image& img, const std::string& why);
  void diagnose(diagnostic_updater::DiagnosticStatusWrapper& stat);

  // Parameters: read once in onInit (ranges checked), runtime ones also through reconfigure_cb.
  DetectorParams params_;
  FrameLimits limits_;
  std::string image_topic_, info_topic_;

  // The engine (worker thread only, once onInit is done)
  std::unique_ptr<jfd3::Detector> detector_;
  std::string model_error_;  // set when the model failed to load; then nothing is subscribed
  jfd3::DetectionResult result_;
  cv::Mat scratch_;

  // ROS communication
  ros::NodeHandle nh_, pnh_;
  std::unique_ptr<image_transport::ImageTransport> it_;
  image_transport::Subscriber image_sub_;
  ros::Subscriber info_sub_;
  ros::Publisher detections_pub_, markers_pub_;
  image_transport::Publisher image_pub_;
  std::mutex connect_mutex_;

  // Latest-frame slot and worker
  std::mutex slot_mutex_;
  std::condition_variable slot_cv_;
  Frame slot_;
  bool stop_ = false;
  uint64_t received_ = 0;
  uint32_t dropped_ = 0;
  std::thread worker_;

  // Camera model and transforms
  std::mutex info_mutex_;
  sensor_msgs::CameraInfoConstPtr info_;
  ros::WallTime info_arrival_;  // when info_ came: a camera_info that stopped shows as its age
  sensor_msgs::CameraInfoConstPtr info_used_;  // worker only: the info bearing_model_ was made of
  BearingModel bearing_model_;
  std::string info_problem_;  // worker only: why info_used_ gives no bearings
  std::unique_ptr<tf2_ros::Buffer> tf_buffer_;
  std::unique_ptr<tf2_ros::TransformListener> tf_listener_;

  // Dynamic reconfigure
  boost::recursive_mutex config_mutex_;
  std::unique_ptr<dynamic_reconfigure::Server<DetectorConfig>> reconfigure_server_;
  Runtime runtime_{};
  bool runtime_changed_ = false;

  // Diagnostics
  std::unique_ptr<diagnostic_updater::Updater> updater_;
  std::unique_ptr<diagnostic_updater::HeaderlessTopicDiagnostic> input_diag_;
  std::unique_ptr<diagnostic_updater::TopicDiagnostic> output_diag_;
  double min_rate_ = 0, max_rate_ = 0;  // read by the frequency diagnostics
  ros::WallTimer diag_timer_;
  ros::Time last_diag_time_;  // diagnostics timer only: to see the ROS clock jump back
  std::mutex stats_mutex_;
  RollingWindow windows_[kNumTimings];
  uint64_t processed_ = 0, rejected_ = 0, rejected_reported_ = 0;
  uint64_t received_reported_ = 0, processed_reported_ = 0;
  ros::WallTime last_report_;
  std::string last_error_;
  ros::WallTime last_error_time_;
  std::string last_encoding_;
  int last_width_ = 0, last_height_ = 0;
  BearingState last_bearing_;
};

DetectorNodelet::~DetectorNodelet() {
  image_sub_.shutdown();
  {
    std::lock_guard<std::mutex> lock(slot_mutex_);
    stop_ = true;
  }
  slot_cv_.notify_all();
  if (worker_.joinable()) worker_.join();
}

void DetectorNodelet::onInit() {
  nh_ = getNodeHandle();
  pnh_ = getPrivateNodeHandle();
  read_params();
  image_topic_ = nh_.resolveName("image");
  info_topic_ = image_transport::getCameraInfoTopic(image_topic_);

  updater_.reset(new diagnostic_updater::Updater(nh_, pnh_, getName()));
  updater_->setHardwareID(image_topic_);
  updater_->add("detector", this, &DetectorNodelet::diagnose);
  last_report_ = ros::WallTime::now();

  try {
    detector_.reset(new jfd3::Detector(to_detector_options(params_)));
  } catch (const std::exception& e) {
    model_error_ = e.what();
    NODELET_FATAL(
        "cannot load the model '%s': %s. The detector stays idle (no topics); pass a jfd3 "
        ".safetensors file as ~model, e.g. model:=/path/to/jfd3_n.safetensors.",
        params_.model.c_str(), e.what());
    updater_->force_update();
    start_diagnostics();
    return;
  }
  const jfd3::ModelInfo& info = detector_->model_info();
  std::string classes;
  for (const auto& c : info.class_names) classes += (classes.empty() ? "" : ", ") + c;
  NODELET_INFO(
      "model %s: arch %s, %ld classes (%s), trained at %ldx%ld, %ld parameters, %d threads, %s",
      info.path.c_str(), info.arch.c_str(), static_cast<long>(info.num_classes), classes.c_str(),
      static_cast<long>(info.input_w), static_cast<long>(info.input_h),
      static_cast<long>(info.num_parameters), detector_->threads(),
      jfd3::precision_name(detector_->options().precision));

  if (!params_.target_frame.empty()) {
    tf_buffer_.reset(new tf2_ros::Buffer());
    tf_listener_.reset(new tf2_ros::TransformListener(*tf_buffer_, nh_));
  }

  min_rate_ = params_.expected_rate;
  max_rate_ =
      params_.expected_rate > 0 ? params_.expected_rate : std::numeric_limits<double>::infinity();
  input_diag_.reset(new diagnostic_updater::HeaderlessTopicDiagnostic(
      "image", *updater_,
      diagnostic_updater::FrequencyStatusParam(&min_rate_, &max_rate_, 0.1, 10)));
  output_diag_.reset(new diagnostic_updater::TopicDiagnostic(
      "detections", *updater_,
      diagnostic_updater::FrequencyStatusParam(&min_rate_, &max_rate_, 0.1, 10),
      diagnostic_updater::TimeStampStatusParam(-1.0, params_.max_stamp_delay)));

  // The server reads the (already checked) parameters back from the parameter server and calls
  // reconfigure_cb once with them.
  reconfigure_server_.reset(new dynamic_reconfigure::Server<DetectorConfig>(config_mutex_, pnh_));
  reconfigure_server_->setCallback(
      [this](DetectorConfig& config, uint32_t level) { reconfigure_cb(config, level); });

  worker_ = std::thread(&DetectorNodelet::worker_loop, this);
  advertise_and_subscribe();
  start_diagnostics();
}

void DetectorNodelet::start_diagnostics() {
  // Started last: the timer runs diagnose() on the callback thread, which must find onInit's
  // members complete (the updater itself is not thread-safe, and onInit runs on the manager's).
  diag_timer_ = nh_.createWallTimer(ros::WallDuration(0.1), [this](const ros::WallTimerEvent&) {
    // The updater schedules its next report on ROS time. When that clock jumps back (a bag
    // played with --loop under sim time) it would stay silent until the clock caught up, a whole
    // bag length; a report now restarts its schedule from the new time.
    const ros::Time now = ros::Time::now();
    if (now < last_diag_time_)
      updater_->force_update();
    else
      updater_->update();
    last_diag_time_ = now;
  });
}

void DetectorNodelet::read_params() {
  std::vector<std::string> problems;
  DetectorParams& p = params_;
  read_param(pnh_, "model", p.model, problems);
  read_param(pnh_, "threads", p.threads, problems);
  read_param(pnh_, "precision", p.precision, problems);
  read_param(pnh_, "score_threshold", p.score_threshold, problems);
  read_param(pnh_, "max_detections", p.max_detections, problems);
  read_param(pnh_, "nms_iou", p.nms_iou, problems);
  read_param(pnh_, "stretch_low_percent", p.stretch_low_percent, problems);
  read_param(pnh_, "stretch_high_percent", p.stretch_high_percent, problems);
  read_param(pnh_, "input_size_policy", p.input_size_policy, problems);
  read_param(pnh_, "input_width", p.input_width, problems);
  read_param(pnh_, "input_height", p.input_height, problems);
  read_param(pnh_, "max_pixels", p.max_pixels, problems);
  read_param(pnh_, "crop_top_rows", p.crop_top_rows, problems);
  read_param(pnh_, "crop_bottom_rows", p.crop_bottom_rows, problems);
  read_param(pnh_, "lazy", p.lazy, problems);
  read_param(pnh_, "target_frame", p.target_frame, problems);
  read_param(pnh_, "tf_timeout", p.tf_timeout, problems);
  read_param(pnh_, "publish_detection_image", p.publish_detection_image, problems);
  read_param(pnh_, "publish_markers", p.publish_markers, problems);
  read_param(pnh_, "marker_lifetime", p.marker_lifetime, problems);
  read_param(pnh_, "marker_length", p.marker_length, problems);
  read_param(pnh_, "stats_window", p.stats_window, problems);
  read_param(pnh_, "expected_rate", p.expected_rate, problems);
  read_param(pnh_, "max_stamp_delay", p.max_stamp_delay, problems);
  for (const auto& msg : validate(p)) problems.push_back("~" + msg);
  for (const auto& msg : problems) NODELET_ERROR("parameter refused: %s", msg.c_str());
  if (p.model.empty()) {
    // Unset: the shipped model, as jfd3_detect does (the launch files pass theirs explicitly).
    p.model = JFD3_DEFAULT_MODEL;
    NODELET_INFO("~model not set: using the shipped model %s", p.model.c_str());
  }

  // The reconfigure server starts from the parameter server: give it the checked values.
  pnh_.setParam("score_threshold", p.score_threshold);
  pnh_.setParam("max_detections", p.max_detections);
  pnh_.setParam("nms_iou", p.nms_iou);
  pnh_.setParam("stretch_low_percent", p.stretch_low_percent);
  pnh_.setParam("stretch_high_percent", p.stretch_high_percent);
  pnh_.setParam("publish_detection_image", p.publish_detection_image);
  pnh_.setParam("publish_markers", p.publish_markers);
  runtime_ = Runtime{
      p.score_threshold, p.stretch_low_percent,     p.stretch_high_percent, p.max_detections,
      p.nms_iou,         p.publish_detection_image, p.publish_markers};

  limits_.max_pixels = p.max_pixels;
  limits_.crop_top_rows = p.crop_top_rows;
  limits_.crop_bottom_rows = p.crop_bottom_rows;
  for (auto& w : windows_) w.set_capacity(static_cast<size_t>(p.stats_window));
  NODELET_INFO("parameters:\n%s", describe(p).c_str());
}

void DetectorNodelet::advertise_and_subscribe() {
  // Held across advertise so a connect callback cannot see half-made publishers.
  std::lock_guard<std::mutex> lock(connect_mutex_);
  ros::SubscriberStatusCallback cb = [this](const ros::SingleSubscriberPublisher&) {
    connect_cb();
  };
  image_transport::SubscriberStatusCallback image_cb =
      [this](const image_transport::SingleSubscriberPublisher&) { connect_cb(); };
  // An outgoing queue of a few arrays: with 1, a subscriber whose connection was not served in
  // time lost arrays under CPU starvation (3 of 358 in a 100 Hz soak); arrays are small and a
  // fast subscriber sees no added latency.
  detections_pub_ = nh_.advertise<DetectionArray>("detections", 10, cb, cb);
  markers_pub_ = nh_.advertise<visualization_msgs::MarkerArray>("markers", 1, cb, cb);
  it_.reset(new image_transport::ImageTransport(nh_));
  image_pub_ = it_->advertise("detection_image", 1, image_cb, image_cb);
  if (!params_.lazy) {
    subscribe();
  } else {
    NODELET_INFO("lazy: %s is subscribed only while detections, markers or detection_image are",
                 image_topic_.c_str());
  }
}

void DetectorNodelet::connect_cb() {
  if (!params_.lazy) return;
  std::lock_guard<std::mutex> lock(connect_mutex_);
  const bool wanted = detections_pub_.getNumSubscribers() > 0 ||
                      markers_pub_.getNumSubscribers() > 0 || image_pub_.getNumSubscribers() > 0;
  if (!wanted && image_sub_) {
    NODELET_DEBUG("lazy: no subscriber left, unsubscribing from %s", image_topic_.c_str());
    image_sub_.shutdown();
    info_sub_.shutdown();
  } else if (wanted && !image_sub_) {
    subscribe();
  }
}

void DetectorNodelet::subscribe() {
  // Queue of 1 and no Nagle delay: the newest frame is the only one worth having.
  image_transport::TransportHints hints("raw", ros::TransportHints().tcpNoDelay(), pnh_);
  image_sub_ = it_->subscribe("image", 1, &DetectorNodelet::image_cb, this, hints);
  info_sub_ = nh_.subscribe(info_topic_, 1, &DetectorNodelet::info_cb, this);
  NODELET_INFO("subscribed to %s and %s", image_topic_.c_str(), info_topic_.c_str());
}

void DetectorNodelet::image_cb(const sensor_msgs::ImageConstPtr& msg) {
  const ros::WallTime arrival = ros::WallTime::now();
  input_diag_->tick();
  {
    std::lock_guard<std::mutex> lock(slot_mutex_);
    if (slot_.msg) ++dropped_;  // replaced before the worker got to it
    slot_ = Frame{msg, arrival};
    ++received_;
  }
  slot_cv_.notify_one();
}

void DetectorNodelet::info_cb(const sensor_msgs::CameraInfoConstPtr& msg) {
  std::lock_guard<std::mutex> lock(info_mutex_);
  info_ = msg;
  info_arrival_ = ros::WallTime::now();
}

void DetectorNodelet::reconfigure_cb(DetectorConfig& config, uint32_t level) {
  // config_mutex_ is held by the server here.
  DetectorParams candidate = params_;
  candidate.score_threshold = config.score_threshold;
  candidate.max_detections = config.max_detections;
  candidate.nms_iou = config.nms_iou;
  candidate.stretch_low_percent = config.stretch_low_percent;
  candidate.stretch_high_percent = config.stretch_high_percent;
  const std::vector<std::string> problems = check_runtime(candidate);
  if (!problems.empty()) {
    for (const auto& p : problems)
      NODELET_WARN("dynamic_reconfigure: refused %s (keeping the previous value)",
                   p.substr(0, p.find("; using")).c_str());
    // Handing the old values back makes the server publish (and dynparam show) what is in force.
    config.score_threshold = runtime_.score_threshold;
    config.max_detections = runtime_.max_detections;
    config.nms_iou = runtime_.nms_iou;
    config.stretch_low_percent = runtime_.stretch_low_percent;
    config.stretch_high_percent = runtime_.stretch_high_percent;
  }
  const Runtime next{config.score_threshold,
                     config.stretch_low_percent,
                     config.stretch_high_percent,
                     config.max_detections,
                     config.nms_iou,
                     config.publish_detection_image,
                     config.publish_markers};
  if (level != ~0u && problems.empty())  // ~0 is the server's first call, with the start values
    NODELET_INFO(
        "dynamic_reconfigure: score_threshold %.3f, max_detections %d, nms_iou %.2f, stretch "
        "%.2f-%.2f %%, detection_image %s, markers %s",
        next.score_threshold, next.max_detections, next.nms_iou, next.stretch_low_percent,
        next.stretch_high_percent, next.publish_detection_image ? "on" : "off",
        next.publish_markers ? "on" : "off");
  runtime_ = next;
  runtime_changed_ = true;
}

void DetectorNodelet::worker_loop() {
  while (true) {
    Frame frame;
    uint32_t dropped = 0;
    {
      std::unique_lock<std::mutex> lock(slot_mutex_);
      slot_cv_.wait(lock, [this] { return stop_ || slot_.msg; });
      if (stop_) return;
      frame = std::move(slot_);
      slot_ = Frame{};
      dropped = dropped_;
    }
    try {
      process(frame, dropped);
    } catch (const std::exception& e) {
      // Nothing may end this thread but shutdown; the frame is reported as an error.
      reject(*frame.msg, std::string("unexpected error: ") + e.what());
    }
  }
}

void DetectorNodelet::apply_runtime(Runtime* out) {
  boost::recursive_mutex::scoped_lock lock(config_mutex_);
  *out = runtime_;
  if (!runtime_changed_) return;
  runtime_changed_ = false;
  detector_->set_score_threshold(static_cast<float>(runtime_.score_threshold));
  detector_->set_max_detections(runtime_.max_detections);
  detector_->set_nms_iou(static_cast<float>(runtime_.nms_iou));
  DetectorParams p = params_;
  p.stretch_low_percent = runtime_.stretch_low_percent;
  p.stretch_high_percent = runtime_.stretch_high_percent;
  detector_->set_preprocess(to_preprocess_options(p));
}

void DetectorNodelet::process(const Frame& frame, uint32_t dropped) {
  const ros::WallTime start = ros::WallTime::now();
  const double queue_wait_ms = (start - frame.arrival).toSec() * 1e3;
  Runtime rt;
  apply_runtime(&rt);
  const sensor_msgs::Image& img = *frame.msg;

  // `full` may view img.data: `frame` keeps the message alive until we return.
  cv::Mat full;
  try {
    full = image_to_mat(img, limits_, scratch_);
    const cv::Mat roi = crop_telemetry(full, limits_);
    if (params_.input_size_policy == "native" && (roi.rows % 32 != 0 || roi.cols % 32 != 0))
      throw FrameError("frame " + std::to_string(roi.cols) + "x" + std::to_string(roi.rows) +
                       " (after cropping) is not a multiple of 32 and ~input_size_policy is "
                       "'native' (set it to 'stretch' or 'letterbox' to resize such frames)");
    detector_->detect(roi, result_);
  } catch (const FrameError& e) {
    reject(img, e.what());
    return;
  } catch (const jfd3::Error& e) {
    reject(img, std::string("detector: ") + e.what());
    return;
  }

  const std::vector<std::string>& names = detector_->model_info().class_names;
  std::vector<Detection> dets(result_.detections.size());
  for (size_t i = 0; i < dets.size(); ++i) {
    const jfd3::Detection& d = result_.detections[i];
    Detection& out = dets[i];
    const float dy = static_cast<float>(limits_.crop_top_rows);
    out.x_min = d.x_min;
    out.y_min = d.y_min + dy;
    out.x_max = d.x_max;
    out.y_max = d.y_max + dy;
    out.score = d.score;
    out.class_id = d.class_id;
    out.class_name = d.class_id >= 0 && static_cast<size_t>(d.class_id) < names.size()
                         ? names[d.class_id]
                         : "class_" + std::to_string(d.class_id);
  }
  BearingState bearing;
  fill_bearings(img, dets, &bearing);

  const jfd3::StageTimes& t = result_.times;
  auto msg = boost::make_shared<DetectionArray>();
  msg->header = img.header;
  msg->image_width = img.width;
  msg->image_height = img.height;
  msg->bearing_frame = bearing.frame;
  msg->bearing_source = bearing.source;
  msg->detections = dets;
  msg->preprocess_ms = static_cast<float>(t.preprocess);
  msg->fdd_ms = static_cast<float>(t.fdd);
  msg->stem_fsgm_ms = static_cast<float>(t.stem_fsgm);
  msg->backbone_ms = static_cast<float>(t.backbone);
  msg->encoder_ms = static_cast<float>(t.encoder);
  msg->decoder_ms = static_cast<float>(t.decoder);
  msg->postprocess_ms = static_cast<float>(t.postprocess);
  msg->processing_ms = static_cast<float>(t.total());
  msg->queue_wait_ms = static_cast<float>(queue_wait_ms);
  msg->frames_dropped = dropped;
  const double stamp_to_publish_ms = (ros::Time::now() - img.header.stamp).toSec() * 1e3;
  msg->stamp_to_publish_ms = static_cast<float>(stamp_to_publish_ms);
  detections_pub_.publish(msg);  // not touched again: intra-process subscribers share it
  output_diag_->tick(img.header.stamp);

  if (rt.publish_markers && markers_pub_.getNumSubscribers() > 0)
    publish_markers(img.header, dets, bearing);
  if (rt.publish_detection_image && image_pub_.getNumSubscribers() > 0)
    publish_detection_image(img.header, full, dets, rt);

  std::lock_guard<std::mutex> lock(stats_mutex_);
  const double values[kNumTimings] = {
      t.preprocess, t.fdd,         t.stem_fsgm, t.backbone,    t.encoder,
      t.decoder,    t.postprocess, t.total(),   queue_wait_ms, stamp_to_publish_ms};
  for (int i = 0; i < kNumTimings; ++i) windows_[i].add(values[i]);
  ++processed_;
  last_encoding_ = img.encoding;
  last_width_ = static_cast<int>(img.width);
  last_height_ = static_cast<int>(img.height);
  if (!dets.empty() || last_bearing_.source == "none") last_bearing_ = bearing;
}

bool DetectorNodelet::wait_for_transform(const std::string& source, const ros::Time& stamp,
                                         std::string* why) {
  // Polled against the wall clock: tf2's own timeout runs on ROS time, which stands still when a
  // bag ends or is paused, and would then hold the worker for good.
  const ros::WallTime deadline = ros::WallTime::now() + ros::WallDuration(params_.tf_timeout);
  while (true) {
    why->clear();
    if (tf_buffer_->canTransform(params_.target_frame, source, stamp, ros::Duration(0), why))
      return true;
    if (ros::WallTime::now() >= deadline || !ros::ok()) return false;
    ros::WallDuration(0.002).sleep();
  }
}

DetectorNodelet::BearingState DetectorNodelet::bearing_state(const sensor_msgs::Image& img,
                                                             bool wait) {
  const std_msgs::Header& header = img.header;
  BearingState s;
  sensor_msgs::CameraInfoConstPtr info;
  {
    std::lock_guard<std::mutex> lock(info_mutex_);
    info = info_;
  }
  if (!info) {
    s.note = "no camera_info received on " + info_topic_;
    return s;
  }
  if (info != info_used_) {
    info_used_ = info;
    info_problem_.clear();
    if (!bearing_model_.set_camera_info(*info, &info_problem_))
      NODELET_WARN_THROTTLE(30, "no bearings: %s (%s)", info_problem_.c_str(), info_topic_.c_str());
    if (info->header.frame_id != header.frame_id)
      NODELET_WARN_ONCE(
          "camera_info frame_id '%s' differs from the image's '%s'; bearings use "
          "the image's",
          info->header.frame_id.c_str(), header.frame_id.c_str());
    // Checked when the info changes only: cheap, and enough to catch a calibration made at
    // another resolution.
    if (info->width != 0 && info->height != 0 &&
        (info->width != img.width || info->height != img.height))
      NODELET_WARN_THROTTLE(30, "camera_info is for %ux%u, but images are %ux%u", info->width,
                            info->height, img.width, img.height);
  }
  if (!bearing_model_.valid()) {
    s.note = info_problem_;
    return s;
  }
  s.source = "camera";
  s.frame = header.frame_id;
  if (params_.target_frame.empty()) {
    s.note = "~target_frame is not set";
    return s;
  }
  std::string why;
  const bool found = wait ? wait_for_transform(header.frame_id, header.stamp, &why)
                          : tf_buffer_->canTransform(params_.target_frame, header.frame_id,
                                                     header.stamp, ros::Duration(0), &why);
  if (!found) {
    s.note = "no transform " + params_.target_frame + " <- '" + header.frame_id +
             "' at the image "
             "stamp: " +
             why;
    return s;
  }
  try {
    s.to_target = tf_buffer_->lookupTransform(params_.target_frame, header.frame_id, header.stamp);
  } catch (const tf2::TransformException& e) {
    s.note = std::string("transform lookup failed: ") + e.what();
    return s;
  }
  s.source = "target";
  s.frame = params_.target_frame;
  s.note.clear();
  return s;
}

void DetectorNodelet::fill_bearings(const sensor_msgs::Image& img, std::vector<Detection>& dets,
                                    BearingState* state) {
  // Waiting for the transform is only worth it when there is something to point at.
  *state = bearing_state(img, !dets.empty());
  if (state->source == "none") return;
  for (Detection& d : dets) {
    const Vec3 ray =
        bearing_model_.optical_ray(0.5 * (d.x_min + d.x_max), 0.5 * (d.y_min + d.y_max));
    Vec3 v = ray;
    AzEl angles;
    if (state->source == "target") {
      geometry_msgs::Vector3Stamped in, out;  // a direction: rotation only
      in.header = img.header;
      in.vector.x = ray.x;
      in.vector.y = ray.y;
      in.vector.z = ray.z;
      tf2::doTransform(in, out, state->to_target);
      v = normalized(Vec3{out.vector.x, out.vector.y, out.vector.z});
      angles = azimuth_elevation_body(v);
    } else {
      angles = azimuth_elevation_optical(v);
    }
    d.has_bearing = true;
    d.bearing.x = v.x;
    d.bearing.y = v.y;
    d.bearing.z = v.z;
    d.azimuth = static_cast<float>(angles.azimuth);
    d.elevation = static_cast<float>(angles.elevation);
  }
}

void DetectorNodelet::publish_markers(const std_msgs::Header& header,
                                      const std::vector<Detection>& dets,
                                      const BearingState& state) {
  auto markers = boost::make_shared<visualization_msgs::MarkerArray>();
  visualization_msgs::Marker clear;
  clear.header.stamp = header.stamp;
  clear.header.frame_id = state.frame.empty() ? header.frame_id : state.frame;
  clear.action = visualization_msgs::Marker::DELETEALL;
  markers->markers.push_back(clear);
  // Rays start at the camera: its position in the target frame, or the optical frame's origin.
  geometry_msgs::Point origin;
  if (state.source == "target") {
    origin.x = state.to_target.transform.translation.x;
    origin.y = state.to_target.transform.translation.y;
    origin.z = state.to_target.transform.translation.z;
  }
  const double len = params_.marker_length;
  int id = 0;
  for (const Detection& d : dets) {
    if (!d.has_bearing) continue;
    visualization_msgs::Marker arrow;
    arrow.header = clear.header;
    arrow.ns = "bearings";
    arrow.id = id;
    arrow.type = visualization_msgs::Marker::ARROW;
    arrow.action = visualization_msgs::Marker::ADD;
    arrow.pose.orientation.w = 1.0;
    geometry_msgs::Point tip;
    tip.x = origin.x + len * d.bearing.x;
    tip.y = origin.y + len * d.bearing.y;
    tip.z = origin.z + len * d.bearing.z;
    arrow.points = {origin, tip};
    arrow.scale.x = 0.005 * len;  // shaft diameter
    arrow.scale.y = 0.015 * len;  // head diameter
    arrow.scale.z = 0.04 * len;   // head length
    arrow.color.r = 1.0f - d.score;
    arrow.color.g = d.score;
    arrow.color.b = 0.2f;
    arrow.color.a = 0.9f;
    arrow.lifetime = ros::Duration(params_.marker_lifetime);
    markers->markers.push_back(arrow);

    visualization_msgs::Marker label = arrow;
    label.ns = "labels";
    label.type = visualization_msgs::Marker::TEXT_VIEW_FACING;
    label.points.clear();
    label.pose.position = tip;
    label.scale.x = label.scale.y = 0.0;
    label.scale.z = 0.03 * len;  // text height
    label.color.r = label.color.g = label.color.b = label.color.a = 1.0f;
    char text[96];
    std::snprintf(text, sizeof(text), "%s %.2f", d.class_name.c_str(), d.score);
    label.text = text;
    markers->markers.push_back(label);
    ++id;
  }
  markers_pub_.publish(markers);
}

void DetectorNodelet::publish_detection_image(const std_msgs::Header& header, const cv::Mat& full,
                                              const std::vector<Detection>& dets,
                                              const Runtime& rt) {
  cv_bridge::CvImage out(header, "bgr8", cv::Mat());
  display_bgr(full, rt.stretch_low_percent, rt.stretch_high_percent, out.image);
  if (limits_.crop_top_rows > 0)
    cv::line(out.image, {0, limits_.crop_top_rows}, {out.image.cols - 1, limits_.crop_top_rows},
             {128, 128, 128});
  if (limits_.crop_bottom_rows > 0) {
    const int y = out.image.rows - limits_.crop_bottom_rows - 1;
    cv::line(out.image, {0, y}, {out.image.cols - 1, y}, {128, 128, 128});
  }
  for (const Detection& d : dets) {
    const cv::Scalar colour(40, 255 * d.score, 255 * (1 - d.score));
    cv::rectangle(out.image, cv::Point2f(d.x_min, d.y_min), cv::Point2f(d.x_max, d.y_max), colour,
                  1);
    char text[96];
    std::snprintf(text, sizeof(text), "%s %.2f", d.class_name.c_str(), d.score);
    cv::putText(out.image, text, cv::Point2f(d.x_min, std::max(10.0f, d.y_min - 3)),
                cv::FONT_HERSHEY_PLAIN, 0.8, colour, 1);
  }
  image_pub_.publish(out.toImageMsg());
}

void DetectorNodelet::reject(const sensor_msgs::Image& img, const std::string& why) {
  NODELET_ERROR_THROTTLE(5, "frame rejected (%s, %ux%u '%s', stamp %.3f): %s", image_topic_.c_str(),
                         img.width, img.height, img.encoding.c_str(), img.header.stamp.toSec(),
                         why.c_str());
  std::lock_guard<std::mutex> lock(stats_mutex_);
  ++rejected_;
  last_error_ = why;
  last_error_time_ = ros::WallTime::now();
}

void DetectorNodelet::diagnose(diagnostic_updater::DiagnosticStatusWrapper& stat) {
  using diagnostic_msgs::DiagnosticStatus;
  stat.add("image topic", image_topic_);
  stat.add("camera_info topic", info_topic_);
  stat.add("model", params_.model);
  if (!model_error_.empty()) {
    stat.summaryf(DiagnosticStatus::ERROR, "model not loaded: %s", model_error_.c_str());
    stat.add("last error", model_error_);
    return;
  }
  const jfd3::ModelInfo& info = detector_->model_info();
  std::string classes;
  for (const auto& c : info.class_names) classes += (classes.empty() ? "" : ", ") + c;
  stat.add("model name", params_.model.substr(params_.model.find_last_of('/') + 1));
  stat.add("model arch", info.arch);
  stat.add("model classes", classes);
  stat.addf("model input size", "%ldx%ld", static_cast<long>(info.input_w),
            static_cast<long>(info.input_h));
  stat.add("model parameters", info.num_parameters);
  stat.add("threads", detector_->threads());
  stat.add("precision", jfd3::precision_name(detector_->options().precision));
  {
    boost::recursive_mutex::scoped_lock lock(config_mutex_);
    stat.add("score threshold", runtime_.score_threshold);
    stat.add("max detections", runtime_.max_detections);
    stat.add("nms iou", runtime_.nms_iou);
  }

  uint64_t received;
  uint32_t dropped;
  {
    std::lock_guard<std::mutex> lock(slot_mutex_);
    received = received_;
    dropped = dropped_;
  }
  const ros::WallTime now = ros::WallTime::now();
  {
    // Bearings keep using the last camera_info when it stops coming (a calibration does not
    // expire); its age tells a stopped camera_info driver from a live one.
    std::lock_guard<std::mutex> lock(info_mutex_);
    if (info_)
      stat.add("camera_info age [s]", (now - info_arrival_).toSec());
    else
      stat.add("camera_info age [s]", std::string("none received"));
  }
  std::lock_guard<std::mutex> lock(stats_mutex_);
  const double dt = std::max(1e-3, (now - last_report_).toSec());
  stat.add("input rate [Hz]", (received - received_reported_) / dt);
  stat.add("output rate [Hz]", (processed_ - processed_reported_) / dt);
  stat.add("frames received", received);
  stat.add("frames processed", processed_);
  stat.add("frames dropped", dropped);
  stat.add("frames rejected", rejected_);
  stat.add("last frame", last_width_ > 0 ? std::to_string(last_width_) + "x" +
                                               std::to_string(last_height_) + " " + last_encoding_
                                         : std::string("none yet"));
  stat.add("last error", last_error_.empty() ? std::string("none") : last_error_);
  if (!last_error_.empty()) stat.add("last error age [s]", (now - last_error_time_).toSec());
  stat.add("bearings",
           last_bearing_.source +
               (last_bearing_.frame.empty() ? std::string() : " (" + last_bearing_.frame + ")"));
  if (!last_bearing_.note.empty()) stat.add("bearings note", last_bearing_.note);
  stat.add("stats window [frames]", params_.stats_window);
  for (int i = 0; i < kNumTimings; ++i) {
    const WindowSummary s = windows_[i].summary();
    const std::string name = kTimingNames[i];
    stat.add(name + " p50 [ms]", s.p50);
    stat.add(name + " p95 [ms]", s.p95);
    stat.add(name + " max [ms]", s.max);
  }

  const uint64_t new_rejections = rejected_ - rejected_reported_;
  if (new_rejections > 0) {
    stat.summaryf(DiagnosticStatus::ERROR, "%lu frame(s) rejected since the last report: %s",
                  static_cast<unsigned long>(new_rejections), last_error_.c_str());
  } else if (!params_.target_frame.empty() && last_bearing_.source == "camera") {
    stat.summaryf(DiagnosticStatus::WARN, "bearings in the camera frame: %s",
                  last_bearing_.note.c_str());
  } else if (received == 0 && params_.lazy) {
    stat.summary(DiagnosticStatus::OK, "lazy: no image yet (subscribed only while an output is)");
  } else if (received == 0) {
    stat.summaryf(DiagnosticStatus::WARN, "no image received yet on %s", image_topic_.c_str());
  } else {
    stat.summaryf(DiagnosticStatus::OK, "processing %dx%d %s: p50 %.1f ms, %u dropped", last_width_,
                  last_height_, last_encoding_.c_str(), windows_[kProcessing].summary().p50,
                  dropped);
  }
  rejected_reported_ = rejected_;
  received_reported_ = received;
  processed_reported_ = processed_;
  last_report_ = now;
}

}  // namespace jfd3_ros

PLUGINLIB_EXPORT_CLASS(jfd3_ros::DetectorNodelet, nodelet::Nodelet)
