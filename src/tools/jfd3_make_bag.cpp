// jfd3_make_bag: turn a video or an image sequence into a rosbag the detector can be played on.
//
//   jfd3_make_bag --video IR_DRONE_025.mp4 --out drone.bag --every 5 --rate 6
//   jfd3_make_bag --images frames/ --out seq.bag --encoding mono16 --static-tf base_link 0 0 1 30
//   -10 0
//
// Writes sensor_msgs/Image on --topic and a pinhole sensor_msgs/CameraInfo beside it (same stamp
// and frame_id, the topic's sibling "camera_info"), one pair per frame at --rate, and optionally
// one latched /tf_static transform from a parent frame to the camera's optical frame. Stamps start
// at --start-time, so the same inputs always give the same bag. Play it with
// `roslaunch jfd3_ros bag.launch bag:=FILE` (docs/ros.md).
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <iostream>
#include <string>
#include <vector>

#include <ros/message_traits.h>
#include <rosbag/bag.h>
#include <sensor_msgs/CameraInfo.h>
#include <sensor_msgs/Image.h>
#include <sensor_msgs/image_encodings.h>
#include <tf2/LinearMath/Matrix3x3.h>
#include <tf2/LinearMath/Quaternion.h>
#include <tf2_msgs/TFMessage.h>
#include <boost/make_shared.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "jfd3_ros/bearing.h"

namespace fs = std::filesystem;

namespace {

const char* const kUsage =
    R"(usage: jfd3_make_bag --out FILE.bag (--video FILE | --images FILE_OR_DIR...) [options]

Input (one of):
  --video FILE          any video OpenCV can decode (e.g. the CC0 IR clips, H.264 MP4)
  --images PATH...      image files, or folders whose .png/.jpg/.jpeg/.tif/.tiff files are
                        taken in name order; 16-bit PNG/TIFF stays 16-bit
Frames:
  --start N             skip the first N frames (default 0)
  --every N             keep every Nth frame (default 1)
  --max-frames N        stop after N kept frames (default: all)
  --repeat N            write the kept frames N times over (default 1)
  --resize WxH          resize every frame (default: as read)
  --encoding E          mono8 (default), mono16, bgr8 or rgb8; 8-bit sources become mono16 as
                        v * 257, 16-bit sources become 8-bit as v / 257
Timing:
  --rate HZ             frames per second (default: the video's rate, else 10)
  --start-time SEC      stamp of the first frame (default 1600000000)
Camera:
  --topic NAME          image topic (default /camera/image_raw); camera_info is its sibling
  --frame-id NAME       frame_id of both (default camera_optical_frame)
  --hfov DEG            horizontal field of view of the pinhole camera_info (default 24)
  --intrinsics FX FY CX CY   explicit camera_info intrinsics instead of --hfov
  --no-camera-info      write images only
  --static-tf PARENT X Y Z YAW PITCH ROLL
                        a latched /tf_static from PARENT to the optical frame: the camera body
                        (x forward, y left, z up) sits at X Y Z [m] in PARENT, turned by YAW
                        (left +), PITCH (down +), ROLL [degrees]; all zero = looking along +x
)";

struct Options {
  std::string out, video;
  std::vector<std::string> images;
  int start = 0, every = 1, max_frames = -1, repeat = 1;
  int resize_w = 0, resize_h = 0;
  std::string encoding = "mono8";
  double rate = 0.0, start_time = 1600000000.0;
  std::string topic = "/camera/image_raw", frame_id = "camera_optical_frame";
  double hfov_deg = 24.0;
  bool explicit_intrinsics = false;
  double fx = 0, fy = 0, cx = 0, cy = 0;
  bool camera_info = true;
  bool static_tf = false;
  std::string tf_parent;
  double tf_xyz[3] = {0, 0, 0}, tf_ypr_deg[3] = {0, 0, 0};
};

[[noreturn]] void fail(const std::string& what) {
  std::cerr << "jfd3_make_bag: " << what << "\n(run with --help for the options)\n";
  std::exit(2);
}

double number(const std::string& flag, const char* text) {
  char* end = nullptr;
  const double v = std::strtod(text, &end);
  if (end == text || *end != '\0' || !std::isfinite(v))
    fail(flag + " expects a number, got '" + text + "'");
  return v;
}

int positive_int(const std::string& flag, const char* text, int min) {
  const double v = number(flag, text);
  if (v != std::floor(v) || v < min || v > 1e9)
    fail(flag + " expects an integer >= " + std::to_string(min) + ", got '" + text + "'");
  return static_cast<int>(v);
}

Options parse(int argc, char** argv) {
  Options o;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&](int k = 0) -> const char* {
      if (i + 1 + k >= argc) fail(a + " needs a value");
      return argv[i + 1 + k];
    };
    if (a == "--help" || a == "-h") {
      std::cout << kUsage;
      std::exit(0);
    } else if (a == "--out") {
      o.out = value(), ++i;
    } else if (a == "--video") {
      o.video = value(), ++i;
    } else if (a == "--images") {
      while (i + 1 < argc && std::string(argv[i + 1]).rfind("--", 0) != 0)
        o.images.push_back(argv[++i]);
      if (o.images.empty()) fail("--images needs at least one file or folder");
    } else if (a == "--start") {
      o.start = positive_int(a, value(), 0), ++i;
    } else if (a == "--every") {
      o.every = positive_int(a, value(), 1), ++i;
    } else if (a == "--max-frames") {
      o.max_frames = positive_int(a, value(), 1), ++i;
    } else if (a == "--repeat") {
      o.repeat = positive_int(a, value(), 1), ++i;
    } else if (a == "--resize") {
      const std::string v = value();
      ++i;
      if (std::sscanf(v.c_str(), "%dx%d", &o.resize_w, &o.resize_h) != 2 || o.resize_w <= 0 ||
          o.resize_h <= 0)
        fail("--resize expects WxH, e.g. 640x512, got '" + v + "'");
    } else if (a == "--encoding") {
      o.encoding = value(), ++i;
      if (o.encoding != "mono8" && o.encoding != "mono16" && o.encoding != "bgr8" &&
          o.encoding != "rgb8")
        fail("--encoding must be mono8, mono16, bgr8 or rgb8, got '" + o.encoding + "'");
    } else if (a == "--rate") {
      o.rate = number(a, value()), ++i;
      if (o.rate <= 0 || o.rate > 10000) fail("--rate must be in (0, 10000] Hz");
    } else if (a == "--start-time") {
      o.start_time = number(a, value()), ++i;
      if (o.start_time < 0 || o.start_time > 4e9) fail("--start-time must be in [0, 4e9] s");
    } else if (a == "--topic") {
      o.topic = value(), ++i;
    } else if (a == "--frame-id") {
      o.frame_id = value(), ++i;
    } else if (a == "--hfov") {
      o.hfov_deg = number(a, value()), ++i;
      if (o.hfov_deg <= 0 || o.hfov_deg >= 180) fail("--hfov must be in (0, 180) degrees");
    } else if (a == "--intrinsics") {
      o.fx = number(a, value(0));
      o.fy = number(a, value(1));
      o.cx = number(a, value(2));
      o.cy = number(a, value(3));
      i += 4;
      if (o.fx <= 0 || o.fy <= 0) fail("--intrinsics needs positive FX and FY");
      o.explicit_intrinsics = true;
    } else if (a == "--no-camera-info") {
      o.camera_info = false;
    } else if (a == "--static-tf") {
      o.tf_parent = value(0);
      for (int k = 0; k < 3; ++k) o.tf_xyz[k] = number(a, value(1 + k));
      for (int k = 0; k < 3; ++k) o.tf_ypr_deg[k] = number(a, value(4 + k));
      i += 7;
      o.static_tf = true;
    } else {
      fail("unknown argument '" + a + "'");
    }
  }
  if (o.out.empty()) fail("--out is required");
  if (o.video.empty() == o.images.empty()) fail("give exactly one of --video and --images");
  if (o.topic.empty() || o.topic[0] != '/')
    fail("--topic must be an absolute name, e.g. /camera/image_raw");
  return o;
}

// Image files in the order given; a folder contributes its image files in name order.
std::vector<std::string> list_images(const std::vector<std::string>& paths) {
  std::vector<std::string> files;
  for (const auto& p : paths) {
    if (!fs::is_directory(p)) {
      if (!fs::exists(p)) fail("no such file: " + p);
      files.push_back(p);
      continue;
    }
    std::vector<std::string> in_dir;
    for (const auto& e : fs::directory_iterator(p)) {
      std::string ext = e.path().extension().string();
      std::transform(ext.begin(), ext.end(), ext.begin(), ::tolower);
      if (ext == ".png" || ext == ".jpg" || ext == ".jpeg" || ext == ".tif" || ext == ".tiff")
        in_dir.push_back(e.path().string());
    }
    std::sort(in_dir.begin(), in_dir.end());
    if (in_dir.empty()) fail("no .png/.jpg/.jpeg/.tif/.tiff files in " + p);
    files.insert(files.end(), in_dir.begin(), in_dir.end());
  }
  return files;
}

// One source frame in the requested encoding (OpenCV order: BGR for colour).
cv::Mat convert(const cv::Mat& in, const Options& o) {
  cv::Mat f = in;
  if (o.resize_w > 0) cv::resize(f, f, cv::Size(o.resize_w, o.resize_h), 0, 0, cv::INTER_AREA);
  const bool colour_out = o.encoding == "bgr8" || o.encoding == "rgb8";
  if (f.channels() == 4) cv::cvtColor(f, f, colour_out ? cv::COLOR_BGRA2BGR : cv::COLOR_BGRA2GRAY);
  if (f.channels() == 3 && !colour_out) cv::cvtColor(f, f, cv::COLOR_BGR2GRAY);
  if (f.channels() == 1 && colour_out) cv::cvtColor(f, f, cv::COLOR_GRAY2BGR);
  const bool wide_in = f.depth() == CV_16U;
  if (o.encoding == "mono16" && !wide_in) f.convertTo(f, CV_16U, 257.0);
  if (o.encoding != "mono16" && wide_in) f.convertTo(f, CV_8U, 1.0 / 257.0);
  if (f.depth() != CV_8U && f.depth() != CV_16U) fail("unsupported pixel depth in the input");
  if (o.encoding == "rgb8") cv::cvtColor(f, f, cv::COLOR_BGR2RGB);
  return f;
}

sensor_msgs::CameraInfo make_info(const Options& o, int w, int h) {
  double fx = o.fx, fy = o.fy, cx = o.cx, cy = o.cy;
  if (!o.explicit_intrinsics) {
    fx = fy = 0.5 * w / std::tan(0.5 * o.hfov_deg * M_PI / 180.0);
    cx = 0.5 * (w - 1);  // ROS intrinsics: pixel centres at integer coordinates
    cy = 0.5 * (h - 1);
  }
  return jfd3_ros::pinhole_camera_info("", w, h, fx, fy, cx, cy);  // frame id: set per message
}

geometry_msgs::TransformStamped make_static_tf(const Options& o, const ros::Time& stamp) {
  const double d = M_PI / 180.0;
  tf2::Quaternion body;
  body.setRPY(o.tf_ypr_deg[2] * d, o.tf_ypr_deg[1] * d, o.tf_ypr_deg[0] * d);
  // Columns: the optical axes (x right, y down, z forward) in body axes (x fwd, y left, z up).
  const tf2::Matrix3x3 body_from_optical(0, 0, 1, -1, 0, 0, 0, -1, 0);
  tf2::Quaternion optical;
  (tf2::Matrix3x3(body) * body_from_optical).getRotation(optical);
  geometry_msgs::TransformStamped t;
  t.header.stamp = stamp;
  t.header.frame_id = o.tf_parent;
  t.child_frame_id = o.frame_id;
  t.transform.translation.x = o.tf_xyz[0];
  t.transform.translation.y = o.tf_xyz[1];
  t.transform.translation.z = o.tf_xyz[2];
  t.transform.rotation.x = optical.x();
  t.transform.rotation.y = optical.y();
  t.transform.rotation.z = optical.z();
  t.transform.rotation.w = optical.w();
  return t;
}

// rosbag play advertises a topic latched when its connection header says so.
boost::shared_ptr<ros::M_string> latched_header() {
  using Traits = ros::message_traits::DataType<tf2_msgs::TFMessage>;
  auto h = boost::make_shared<ros::M_string>();
  (*h)["callerid"] = "/jfd3_make_bag";
  (*h)["latching"] = "1";
  (*h)["type"] = Traits::value();
  (*h)["md5sum"] = ros::message_traits::MD5Sum<tf2_msgs::TFMessage>::value();
  (*h)["message_definition"] = ros::message_traits::Definition<tf2_msgs::TFMessage>::value();
  return h;
}

}  // namespace

int main(int argc, char** argv) {
  const Options o = parse(argc, argv);

  // Read and keep the selected frames (the clips this is for are short).
  std::vector<cv::Mat> frames;
  double source_fps = 0;
  auto keep = [&](const cv::Mat& f, int index) {
    if (index < o.start || (index - o.start) % o.every != 0) return true;
    frames.push_back(convert(f, o));
    return o.max_frames < 0 || static_cast<int>(frames.size()) < o.max_frames;
  };
  if (!o.video.empty()) {
    cv::VideoCapture cap(o.video);
    if (!cap.isOpened()) fail("cannot open the video " + o.video);
    source_fps = cap.get(cv::CAP_PROP_FPS);
    cv::Mat f;
    for (int index = 0; cap.read(f); ++index)
      if (!keep(f, index)) break;
  } else {
    const std::vector<std::string> files = list_images(o.images);
    for (size_t index = 0; index < files.size(); ++index) {
      const cv::Mat f = cv::imread(files[index], cv::IMREAD_UNCHANGED);
      if (f.empty()) fail("cannot read the image " + files[index]);
      if (!keep(f, static_cast<int>(index))) break;
    }
  }
  if (frames.empty()) fail("no frames selected from the input");
  for (const auto& f : frames)
    if (f.size() != frames[0].size()) fail("frames differ in size; pass --resize WxH");

  const double rate = o.rate > 0 ? o.rate : (source_fps > 0 ? source_fps / o.every : 10.0);
  const int w = frames[0].cols, h = frames[0].rows;
  const std::string info_topic = o.topic.substr(0, o.topic.rfind('/') + 1) + "camera_info";
  const sensor_msgs::CameraInfo info = make_info(o, w, h);

  rosbag::Bag bag;
  try {
    bag.open(o.out, rosbag::bagmode::Write);
  } catch (const rosbag::BagException& e) {
    fail("cannot write " + o.out + ": " + e.what());
  }
  const ros::Time t0(o.start_time);
  if (o.static_tf) {
    tf2_msgs::TFMessage tf;
    tf.transforms.push_back(make_static_tf(o, t0));
    bag.write("/tf_static", t0, tf, latched_header());
  }
  const size_t total = frames.size() * o.repeat;
  for (size_t n = 0; n < total; ++n) {
    const cv::Mat& f = frames[n % frames.size()];
    const ros::Time stamp = t0 + ros::Duration(n / rate);
    sensor_msgs::Image img;
    img.header.seq = static_cast<uint32_t>(n);
    img.header.stamp = stamp;
    img.header.frame_id = o.frame_id;
    img.width = w;
    img.height = h;
    img.encoding = o.encoding;
    img.is_bigendian = 0;
    img.step = static_cast<uint32_t>(w * f.elemSize());
    img.data.resize(static_cast<size_t>(img.step) * h);
    for (int r = 0; r < h; ++r) std::memcpy(&img.data[r * img.step], f.ptr(r), img.step);
    bag.write(o.topic, stamp, img);
    if (o.camera_info) {
      sensor_msgs::CameraInfo ci = info;
      ci.header = img.header;
      bag.write(info_topic, stamp, ci);
    }
    if ((n + 1) % 100 == 0) std::cerr << "  " << n + 1 << "/" << total << " frames\n";
  }
  bag.close();
  std::printf("wrote %s: %zu frames %dx%d %s at %.3g Hz (%.1f s) on %s%s%s\n", o.out.c_str(), total,
              w, h, o.encoding.c_str(), rate, total / rate, o.topic.c_str(),
              o.camera_info ? (" + " + info_topic).c_str() : "",
              o.static_tf ? (", /tf_static " + o.tf_parent + " -> " + o.frame_id).c_str() : "");
  return 0;
}
