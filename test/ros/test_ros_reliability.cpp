// Reliability rostests of the jfd3_ros/Detector nodelet (issue 8; docs/reliability.md). The graph
// comes from the .test file that runs this binary with a filter:
//   soak.test     Soak.*     one detector (cam_s) fed at 30 Hz and at 100 Hz for ~duration each:
//                            up, RSS flat, every frame processed or counted, no backlog
//   multi.test    Multi.*    three detectors in one manager, each on its own camera: no
//                            interference (each output equals a lone run on its own input)
//   faults.test   Fault.*    bad model files, camera_info and transforms that stop or jump,
//                            NaN, blank and saturated frames, sizes changing every frame,
//                            SIGINT/SIGTERM of the standalone node
//   simtime.test  SimTime.*  sim time going backwards (a bag loop)
// The model is the fixed-seed random reference weights (score_threshold 0 keeps 100 boxes per
// frame, so every frame has detections to compare and to point bearings at).
#include <fcntl.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <cstdio>
#include <fstream>
#include <limits>
#include <map>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include <nodelet/NodeletLoad.h>
#include <nodelet/NodeletUnload.h>
#include <rosgraph_msgs/Clock.h>
#include <tf2_ros/static_transform_broadcaster.h>
#include <tf2_ros/transform_broadcaster.h>

#include "reliability_util.h"
#include "ros_test_util.h"

extern char** environ;

namespace {

using namespace jfd3_ros_test;  // NOLINT: the shared test helpers
using diagnostic_msgs::DiagnosticStatus;

// The node's own counters, from one diagnostics report.
struct Counters {
  double received = 0, processed = 0, dropped = 0, rejected = 0;
  bool idle() const { return received == processed + dropped + rejected; }
};
Counters counters(const DiagnosticStatus& s) {
  return {Diagnostics::number(s, "frames received"), Diagnostics::number(s, "frames processed"),
          Diagnostics::number(s, "frames dropped"), Diagnostics::number(s, "frames rejected")};
}

// Waits for a report in which every frame received has been processed, dropped or rejected,
// and at least `min_received` arrived.
// An idle report made after the call (a held one may not count the frames just sent yet).
DiagnosticStatus wait_idle(Diagnostics& diag, const std::string& status, double min_received,
                           double timeout = kTimeout) {
  return diag.wait_for_new(
      status,
      [&](const DiagnosticStatus& s) {
        const Counters c = counters(s);
        return c.idle() && c.received >= min_received;
      },
      timeout);
}

double param(const std::string& name, double fallback) {
  return ros::NodeHandle("~").param(name, fallback);
}

// ----- soak.test --------------------------------------------------------------------------------

struct SoakGraph {
  ros::NodeHandle nh;
  Diagnostics diagnostics{nh};
  Camera cam{nh, "/cam_s"};
};
SoakGraph* soak = nullptr;

// Streams WxH mono8 frames at `rate` for `duration` seconds into cam_s, then checks and prints
// what the issue asks for. Figures go to the test's XML as properties too.
void run_soak(double rate) {
  const double duration = param("duration", 30.0);
  const int w = static_cast<int>(param("width", 320)), h = static_cast<int>(param("height", 256));
  const double warmup = std::min(param("warmup", 10.0), duration / 2);
  // Latency is bounded by the frame's own processing, not by a wall-clock figure: on the shared
  // 2-core machine one 320x256 frame took from 70 ms to 9 s depending on what else ran.
  const double max_latency_over_ms = param("max_latency_over_processing_ms", 1000.0);
  const double max_rss_growth_kb = param("max_rss_growth_kb", 16384.0);
  const std::string status = "cam_s/detector: detector";
  const std::string frame_id = "cam_s_optical";
  if (!soak) soak = new SoakGraph;  // here: the other .test files have no cam_s
  Camera& cam = soak->cam;
  ASSERT_TRUE(cam.wait_for_detector()) << "the detector never subscribed";
  const int pid = node_pid("/manager");
  ASSERT_GT(pid, 0) << "no pid for /manager";

  // Warm-up frames: the first frame of a size prepares the model for it.
  for (int i = 0; i < 2; ++i) ASSERT_TRUE(cam.detect(mono8_msg(h, w, frame_id, ros::Time(0), 7)));
  const DiagnosticStatus before = wait_idle(soak->diagnostics, status, 2);
  ASSERT_FALSE(before.name.empty()) << "the detector did not settle before the soak";
  const Counters c0 = counters(before);
  const size_t arrays_before = cam.arrays().size();

  // Resident memory of the manager, sampled twice a second while the stream runs.
  std::vector<std::pair<double, double>> rss;  // (s since start, kB)
  std::mutex rss_mutex;
  std::atomic<bool> streaming{true};
  const ros::WallTime t0 = ros::WallTime::now();
  std::thread sampler([&] {
    while (streaming) {
      const long kb = rss_kb(pid);
      {
        std::lock_guard<std::mutex> lock(rss_mutex);
        rss.emplace_back((ros::WallTime::now() - t0).toSec(), static_cast<double>(kb));
      }
      ros::WallDuration(0.5).sleep();
    }
  });

  // The stream: four different scenes in turn, stamped as published, on a fixed schedule (a
  // late frame is sent at once, not skipped, as a camera driver would).
  std::vector<cv::Mat> scenes;
  for (int s = 0; s < 4; ++s) scenes.push_back(scene8(h, w, 11 + s));
  std::map<ros::Time, int> sent;
  const ros::WallDuration period(1.0 / rate);
  ros::WallTime next = t0;
  for (int i = 0; (ros::WallTime::now() - t0).toSec() < duration && ros::ok(); ++i) {
    const ros::WallTime now = ros::WallTime::now();
    if (next > now) (next - now).sleep();
    next += period;
    auto msg = to_msg(scenes[i % 4], "mono8", frame_id, cam.unique_stamp());
    sent[msg->header.stamp] = i;
    cam.image_pub_.publish(msg);
  }
  const double streamed = (ros::WallTime::now() - t0).toSec();
  streaming = false;
  sampler.join();
  ASSERT_TRUE(process_alive(pid)) << "the manager died during the soak";

  // Every frame that reached the node is accounted for, and every processed one was published.
  const DiagnosticStatus after = wait_idle(soak->diagnostics, status, c0.received + 1);
  ASSERT_FALSE(after.name.empty()) << "the detector never became idle after the stream";
  const Counters c1 = counters(after);
  const double received = c1.received - c0.received, processed = c1.processed - c0.processed,
               dropped = c1.dropped - c0.dropped, rejected = c1.rejected - c0.rejected;
  std::vector<jfd3_ros::DetectionArrayConstPtr> arrays;
  wait_until(cam.mutex(), cam.cv(), 10.0, [&] {
    return cam.arrays_locked().size() - arrays_before >= static_cast<size_t>(processed);
  });
  const auto all = cam.arrays();
  arrays.assign(all.begin() + static_cast<long>(arrays_before), all.end());

  const double n_sent = static_cast<double>(sent.size());
  EXPECT_EQ(rejected, 0) << Diagnostics::value(after, "last error");
  EXPECT_EQ(received, processed + dropped) << "a frame neither processed nor counted as dropped";
  // Published: the node's counter. Delivered to this test: all but a few at most (with the
  // outgoing queue of 1 that `detections` had, 3 of 358 were lost at 100 Hz, load 8 on 2 cores;
  // the queue is 10 now).
  EXPECT_LE(static_cast<double>(arrays.size()), processed);
  EXPECT_GE(static_cast<double>(arrays.size()), 0.97 * processed) << "arrays not delivered";
  EXPECT_LE(received, n_sent);
  EXPECT_GT(processed, 0.0);
  // Sent but not received: roscpp's queue of 1 discards a frame that arrives while the callback
  // thread waits for CPU; the node cannot count those (only reported). What shows the callback
  // never blocks on detection: when fewer frames were processed than came, the rest were
  // dropped from the slot (a blocking callback would process every frame it received).
  if (processed < 0.8 * received) {
    EXPECT_GT(dropped, 0.0) << "the callback waits for detection";
  }

  // Outputs in order, each of a frame we sent, with its header.
  std::vector<double> latency, processing, queue_wait;
  ros::Time previous;
  for (const auto& a : arrays) {
    EXPECT_EQ(sent.count(a->header.stamp), 1u) << "an array for a stamp never sent";
    EXPECT_EQ(a->header.frame_id, frame_id);
    EXPECT_GT(a->header.stamp, previous) << "arrays out of order";
    previous = a->header.stamp;
    latency.push_back(a->stamp_to_publish_ms);
    processing.push_back(a->processing_ms);
    queue_wait.push_back(a->queue_wait_ms);
  }
  const double proc_max = percentile(processing, 100);
  const double lat_p50 = percentile(latency, 50), lat_p95 = percentile(latency, 95),
               lat_max = percentile(latency, 100);
  // A frame's latency is its wait in the slot plus its processing; waiting behind others (a
  // queue) would add whole processing times.
  EXPECT_LE(lat_max, 3.0 * proc_max + max_latency_over_ms) << "stamp-to-publish latency unbounded";
  for (double q : queue_wait)
    EXPECT_LT(q, 2.0 * proc_max + 50.0) << "a frame waited longer than a processing time";
  // No backlog: what a frame spends outside its own processing (transport and the slot) is
  // the same in the last quarter of the run as in the first. (Processing time itself follows
  // the machine's load, which changes during a run.)
  std::vector<double> waiting;
  for (size_t k = 0; k < latency.size(); ++k) waiting.push_back(latency[k] - processing[k]);
  const size_t quarter = waiting.size() / 4;
  if (quarter >= 3) {
    const std::vector<double> first(waiting.begin(), waiting.begin() + static_cast<long>(quarter));
    const std::vector<double> last(waiting.end() - static_cast<long>(quarter), waiting.end());
    EXPECT_LE(percentile(last, 50), 2.0 * percentile(first, 50) + 50.0)
        << "frames wait longer and longer: a backlog";
  }

  // RSS after the warm-up: slope and growth.
  std::vector<std::pair<double, double>> steady;
  for (const auto& p : rss)
    if (p.first >= warmup && p.second > 0) steady.emplace_back(p.first, p.second);
  ASSERT_GE(steady.size(), 2u) << "too few RSS samples after the warm-up";
  const double slope_kb_min = slope(steady) * 60.0;
  const double growth_kb = steady.back().second - steady.front().second;
  double peak_kb = 0;
  for (const auto& p : rss) peak_kb = std::max(peak_kb, p.second);
  EXPECT_LE(growth_kb, max_rss_growth_kb) << "resident memory grows after the warm-up";

  // Still answering.
  EXPECT_TRUE(cam.detect(mono8_msg(h, w, frame_id, ros::Time(0), 7))) << "no answer after soak";

  char line[1024];
  std::snprintf(line, sizeof(line),
                "soak %.0f Hz %dx%d mono8, %.1f s: sent %.0f, received %.0f, processed %.0f "
                "(%.1f Hz), dropped %.0f, rejected %.0f, lost before the callback %.0f; "
                "stamp-to-publish p50 %.1f p95 %.1f max %.1f ms; processing p50 %.1f p95 %.1f "
                "max %.1f ms; queue wait p95 %.1f max %.1f ms; RSS %.0f -> %.0f kB (peak %.0f), "
                "after %.0f s warm-up: growth %.0f kB, slope %.1f kB/min over %zu samples",
                rate, w, h, streamed, n_sent, received, processed, processed / streamed, dropped,
                rejected, n_sent - received, lat_p50, lat_p95, lat_max, percentile(processing, 50),
                percentile(processing, 95), proc_max, percentile(queue_wait, 95),
                percentile(queue_wait, 100), steady.front().second, steady.back().second, peak_kb,
                warmup, growth_kb, slope_kb_min, steady.size());
  std::printf("%s\n", line);
  std::fflush(stdout);
  ::testing::Test::RecordProperty("figures", line);
  const std::string out = ros::NodeHandle("~").param<std::string>("summary_file", "");
  if (!out.empty()) std::ofstream(out, std::ios::app) << line << "\n";
}

TEST(Soak, At30Hz) { run_soak(30.0); }
TEST(Soak, At100Hz) { run_soak(100.0); }

// ----- multi.test -------------------------------------------------------------------------------

struct CameraSpec {
  std::string ns, frame_id;
  int w, h;
};
const std::vector<CameraSpec> kCameras = {
    {"/cam_1", "cam_1_optical", 320, 256},
    {"/cam_2", "cam_2_optical", 256, 192},
    {"/cam_3", "cam_3_optical", 160, 128},
};
constexpr int kScenes = 3;

// Scene k of camera c: different on every camera and in every round.
sensor_msgs::ImagePtr scene_msg(size_t c, int k, const ros::Time& stamp) {
  const CameraSpec& s = kCameras[c];
  return to_msg(scene8(s.h, s.w, 100 * static_cast<int>(c) + k), "mono8", s.frame_id, stamp);
}

TEST(Multi, EachDetectorAnswersItsOwnCameraAsIfAlone) {
  ros::NodeHandle nh;
  Diagnostics diag(nh);
  std::vector<std::unique_ptr<Camera>> cams;
  for (const auto& s : kCameras) cams.emplace_back(new Camera(nh, s.ns));
  for (auto& cam : cams) ASSERT_TRUE(cam->wait_for_detector());

  // Alone: each camera's scenes, one frame at a time, the other detectors idle.
  std::vector<std::vector<jfd3_ros::DetectionArrayConstPtr>> alone(cams.size());
  for (size_t c = 0; c < cams.size(); ++c) {
    ASSERT_TRUE(cams[c]->detect(scene_msg(c, 0, ros::Time(0))));  // prepares this size
    for (int k = 0; k < kScenes; ++k) {
      alone[c].push_back(cams[c]->detect(scene_msg(c, k, ros::Time(0))));
      ASSERT_TRUE(alone[c].back()) << kCameras[c].ns << " scene " << k;
      ASSERT_FALSE(alone[c].back()->detections.empty());
    }
  }

  // Together, one frame each at the same moment: the three workers run at once.
  for (int k = 0; k < kScenes; ++k) {
    std::vector<ros::Time> stamps;
    for (size_t c = 0; c < cams.size(); ++c) {
      auto msg = scene_msg(c, k, cams[c]->unique_stamp());
      stamps.push_back(msg->header.stamp);
      cams[c]->image_pub_.publish(msg);
    }
    for (size_t c = 0; c < cams.size(); ++c) {
      const auto a = cams[c]->wait_for_stamp(stamps[c]);
      ASSERT_TRUE(a) << kCameras[c].ns << " scene " << k;
      EXPECT_EQ(a->header.frame_id, kCameras[c].frame_id);
      EXPECT_EQ(a->image_width, static_cast<uint32_t>(kCameras[c].w));
      EXPECT_EQ(a->image_height, static_cast<uint32_t>(kCameras[c].h));
      expect_same_detections(*alone[c][k], *a,
                             kCameras[c].ns + " together, scene " + std::to_string(k));
    }
  }

  // A stream on all three at 30 Hz for a few seconds: every output is its own camera's, of a
  // frame sent there, and equals the lone run on that scene.
  std::vector<std::map<ros::Time, int>> sent(cams.size());
  std::vector<size_t> first(cams.size());
  for (size_t c = 0; c < cams.size(); ++c) first[c] = cams[c]->arrays().size();
  const double duration = param("duration", 6.0);
  const ros::WallTime t0 = ros::WallTime::now();
  ros::WallRate rate(30.0);
  for (int i = 0; (ros::WallTime::now() - t0).toSec() < duration; ++i) {
    for (size_t c = 0; c < cams.size(); ++c) {
      auto msg = scene_msg(c, i % kScenes, cams[c]->unique_stamp());
      sent[c][msg->header.stamp] = i % kScenes;
      cams[c]->image_pub_.publish(msg);
    }
    rate.sleep();
  }
  for (size_t c = 0; c < cams.size(); ++c) {
    const std::string status = kCameras[c].ns.substr(1) + "/detector: detector";
    const DiagnosticStatus idle = wait_idle(diag, status, 1);
    ASSERT_FALSE(idle.name.empty()) << status << " never became idle";
    EXPECT_EQ(Diagnostics::number(idle, "frames rejected"), 0.0);
    const auto last = cams[c]->wait_for_stamp(sent[c].rbegin()->first);
    ASSERT_TRUE(last) << kCameras[c].ns << ": the newest frame must be processed";
    const auto arrays = cams[c]->arrays();
    size_t checked = 0;
    for (size_t j = first[c]; j < arrays.size(); ++j) {
      const auto& a = arrays[j];
      const auto it = sent[c].find(a->header.stamp);
      ASSERT_NE(it, sent[c].end()) << kCameras[c].ns << ": an array for a stamp never sent there";
      EXPECT_EQ(a->header.frame_id, kCameras[c].frame_id);
      expect_same_detections(*alone[c][it->second], *a,
                             kCameras[c].ns + " streaming, scene " + std::to_string(it->second));
      ++checked;
    }
    EXPECT_GT(checked, 3u) << kCameras[c].ns;
    std::printf("%s: %zu frames sent, %zu arrays checked against the lone run\n",
                kCameras[c].ns.c_str(), sent[c].size(), checked);
  }
}

// ----- faults.test ------------------------------------------------------------------------------
//   cam_f  target_frame gimbal_base (transforms published by the test on /tf), tf_timeout 0.2
//   cam_z  no target frame, max_pixels 1e6; blank, saturated, NaN and size-changing frames
//   cam_t* loaded by the test with bad model files; cam_sig a standalone `detector` process

struct FaultGraph {
  ros::NodeHandle nh;
  Diagnostics diagnostics{nh};
  Camera f{nh, "/cam_f"}, z{nh, "/cam_z"};
  tf2_ros::TransformBroadcaster tf;
};
FaultGraph* faults = nullptr;

class Fault : public ::testing::Test {
 protected:
  static void SetUpTestSuite() { faults = new FaultGraph; }
  static void TearDownTestSuite() {
    delete faults;
    faults = nullptr;
  }
};

std::string read_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}
void write_file(const std::string& path, const std::string& bytes) {
  std::ofstream(path, std::ios::binary) << bytes;
}

// Loads a detector into /manager through its service (as roslaunch does), with `model`.
bool load_detector(const std::string& name, const std::string& model) {
  ros::param::set(name + "/model", model);
  ros::param::set(name + "/diagnostic_period", 0.2);
  nodelet::NodeletLoad srv;
  srv.request.name = name;
  srv.request.type = "jfd3_ros/Detector";
  return ros::service::call("/manager/load_nodelet", srv) && srv.response.success;
}
void unload_detector(const std::string& name) {
  nodelet::NodeletUnload srv;
  srv.request.name = name;
  ros::service::call("/manager/unload_nodelet", srv);
}

TEST_F(Fault, BadModelFilesAreFatalWithTheReason) {
  const std::string model = ros::NodeHandle("~").param<std::string>("model", "");
  const std::string good = read_file(model);
  ASSERT_GT(good.size(), 1000u) << "cannot read the reference model " << model;
  char dir_template[] = "/tmp/jfd3_bad_models_XXXXXX";
  ASSERT_NE(::mkdtemp(dir_template), nullptr);
  const std::string dir = dir_template;

  // The architecture is a metadata string of the container; the same length keeps the header.
  std::string other_arch = good;
  const size_t at = other_arch.find("\"arch\":\"jfd3-n\"");
  ASSERT_NE(at, std::string::npos) << "the reference model's metadata changed";
  other_arch.replace(at, 15, "\"arch\":\"yolo-8\"");
  struct Case {
    std::string file, bytes, why;
  };
  const std::vector<Case> cases = {
      {"truncated.safetensors", good.substr(0, good.size() / 2), ""},
      {"empty.safetensors", "", ""},
      {"header_only.safetensors", good.substr(0, 64), ""},
      {"other_arch.safetensors", other_arch, "unknown arch 'yolo-8'"},
  };
  const int manager = node_pid("/manager");
  ASSERT_GT(manager, 0);
  for (size_t i = 0; i < cases.size(); ++i) {
    const Case& c = cases[i];
    const std::string path = dir + "/" + c.file;
    write_file(path, c.bytes);
    const std::string name = "/cam_t" + std::to_string(i) + "/detector";
    // The nodelet itself loads: the model error is its state, reported, not a load failure.
    EXPECT_TRUE(load_detector(name, path)) << c.file;
    // (The updater's first status is its own "Node starting up".)
    const DiagnosticStatus s =
        faults->diagnostics.wait_for(name.substr(1) + ": detector", [](const DiagnosticStatus& d) {
          return d.message.find("model not loaded") != std::string::npos;
        });
    ASSERT_FALSE(s.name.empty()) << c.file << ": no diagnostics";
    EXPECT_EQ(s.level, DiagnosticStatus::ERROR) << c.file;
    EXPECT_NE(s.message.find("model not loaded"), std::string::npos) << s.message;
    const std::string reason = Diagnostics::value(s, "last error");
    EXPECT_NE(reason.find(path), std::string::npos) << c.file << ": names the file: " << reason;
    if (!c.why.empty()) {
      EXPECT_NE(reason.find(c.why), std::string::npos) << reason;
    }
    std::printf("%s -> %s\n", c.file.c_str(), reason.c_str());
    EXPECT_TRUE(process_alive(manager)) << "the manager died on " << c.file;
    unload_detector(name);
    std::remove(path.c_str());
  }
  ::rmdir(dir.c_str());
  // The manager's working detectors are unaffected. (A single frame may be lost on the way when
  // the machine is loaded, roscpp's subscriber queue being 1: up to three are sent.)
  bool answered = false;
  for (int i = 0; i < 3 && !answered; ++i) {
    answered = static_cast<bool>(faults->z.detect(mono8_msg(128, 160, "cam_z_optical", ros::Time(0))));
  }
  EXPECT_TRUE(answered);
}

void send_transform(const ros::Time& stamp, double yaw_deg) {
  geometry_msgs::TransformStamped t;
  t.header.stamp = stamp;
  t.header.frame_id = "gimbal_base";
  t.child_frame_id = "cam_f_optical";
  tf2::Quaternion q;
  parent_from_optical(yaw_deg * kDeg, 0.0).getRotation(q);
  t.transform.rotation.x = q.x();
  t.transform.rotation.y = q.y();
  t.transform.rotation.z = q.z();
  t.transform.rotation.w = q.w();
  faults->tf.sendTransform(t);
}

TEST_F(Fault, TransformThatJumpsOrStopsIsFollowedAndReported) {
  Camera& cam = faults->f;
  ASSERT_TRUE(cam.wait_for_detector());
  cam.info_pub_.publish(camera_info("cam_f_optical", 320, 256, 300, 300, 160, 128));
  const std::string status = "cam_f/detector: detector";
  auto frame = [&](double yaw_deg, bool with_tf) {
    auto msg = mono8_msg(256, 320, "cam_f_optical", cam.unique_stamp(), 5);
    if (with_tf) send_transform(msg->header.stamp, yaw_deg);
    return cam.detect(msg);
  };
  // camera_info is latched: wait until the detector uses it.
  jfd3_ros::DetectionArrayConstPtr a;
  for (int i = 0; i < 50 && (!a || a->bearing_source == "none"); ++i) a = frame(0.0, true);
  ASSERT_TRUE(a);
  ASSERT_EQ(a->bearing_source, "target");
  ASSERT_FALSE(a->detections.empty());

  // A jump of the gimbal by 40 deg: the same boxes, each bearing 40 deg further left.
  const auto b = frame(40.0, true);
  ASSERT_TRUE(b);
  ASSERT_EQ(b->bearing_source, "target");
  ASSERT_EQ(a->detections.size(), b->detections.size());
  for (size_t i = 0; i < a->detections.size(); ++i) {
    EXPECT_NEAR(b->detections[i].azimuth - a->detections[i].azimuth, 40 * kDeg, 1e-3) << i;
    EXPECT_NEAR(b->detections[i].elevation, a->detections[i].elevation, 1e-3) << i;
  }

  // The transform stops: the optical frame, and a WARN naming the missing transform.
  const auto c = frame(40.0, false);
  ASSERT_TRUE(c);
  EXPECT_EQ(c->bearing_source, "camera");
  EXPECT_EQ(c->bearing_frame, "cam_f_optical");
  for (const auto& d : c->detections) EXPECT_TRUE(d.has_bearing);
  const DiagnosticStatus warn = faults->diagnostics.wait_for(
      status, [](const DiagnosticStatus& s) { return s.level == DiagnosticStatus::WARN; });
  ASSERT_FALSE(warn.name.empty()) << "no WARN while the transform is missing";
  EXPECT_NE(warn.message.find("no transform gimbal_base <- 'cam_f_optical'"), std::string::npos)
      << warn.message;

  // It comes back: target bearings again, and the status recovers.
  const auto d = frame(0.0, true);
  ASSERT_TRUE(d);
  EXPECT_EQ(d->bearing_source, "target");
  expect_same_detections(*a, *d, "after the transform came back");
  for (size_t i = 0; i < a->detections.size() && i < d->detections.size(); ++i)
    EXPECT_NEAR(d->detections[i].azimuth, a->detections[i].azimuth, 1e-4);
  const DiagnosticStatus ok = faults->diagnostics.wait_for(
      status, [](const DiagnosticStatus& s) { return s.level == DiagnosticStatus::OK; });
  EXPECT_FALSE(ok.name.empty()) << "the status stays WARN after the transform came back";
}

TEST_F(Fault, CameraInfoThatStopsKeepsTheLastCalibration) {
  Camera& cam = faults->z;
  ASSERT_TRUE(cam.wait_for_detector());
  const std::string status = "cam_z/detector: detector";
  cam.info_pub_.publish(camera_info("cam_z_optical", 320, 256, 300, 300, 160, 128));
  jfd3_ros::DetectionArrayConstPtr a;
  for (int i = 0; i < 50 && (!a || a->bearing_source == "none"); ++i)
    a = cam.detect(mono8_msg(256, 320, "cam_z_optical", ros::Time(0), 5));
  ASSERT_TRUE(a);
  ASSERT_EQ(a->bearing_source, "camera");
  // The driver stops publishing camera_info.
  cam.info_pub_.shutdown();
  const DiagnosticStatus aged = faults->diagnostics.wait_for(status, [](const DiagnosticStatus& s) {
    return Diagnostics::number(s, "camera_info age [s]") >= 2.0;
  });
  ASSERT_FALSE(aged.name.empty()) << "camera_info age not reported";
  const auto b = cam.detect(mono8_msg(256, 320, "cam_z_optical", ros::Time(0), 5));
  ASSERT_TRUE(b);
  EXPECT_EQ(b->bearing_source, "camera") << "bearings stop with the camera_info stream";
  expect_same_detections(*a, *b, "same frame after camera_info stopped");
  for (size_t i = 0; i < a->detections.size() && i < b->detections.size(); ++i)
    EXPECT_NEAR(b->detections[i].azimuth, a->detections[i].azimuth, 1e-6);
}

TEST_F(Fault, FloatFramesWithNanAreRefusedClearly) {
  Camera& cam = faults->z;
  ASSERT_TRUE(cam.wait_for_detector());
  const std::string status = "cam_z/detector: detector";
  const DiagnosticStatus before =
      faults->diagnostics.wait_for(status, [](const DiagnosticStatus&) { return true; });
  ASSERT_FALSE(before.name.empty());
  cv::Mat f(128, 160, CV_32FC1, cv::Scalar(0.5f));
  f.at<float>(3, 4) = std::nanf("");
  f.at<float>(5, 6) = std::numeric_limits<float>::infinity();
  auto msg = to_msg(f, "32FC1", "cam_z_optical", cam.unique_stamp());
  cam.image_pub_.publish(msg);
  const DiagnosticStatus after =
      faults->diagnostics.wait_for(status, [&](const DiagnosticStatus& s) {
        return Diagnostics::number(s, "frames rejected") >
               Diagnostics::number(before, "frames rejected");
      });
  ASSERT_FALSE(after.name.empty()) << "a 32FC1 frame was not refused";
  EXPECT_NE(Diagnostics::value(after, "last error").find("unsupported encoding '32FC1'"),
            std::string::npos)
      << Diagnostics::value(after, "last error");
  EXPECT_FALSE(cam.wait_for_stamp(msg->header.stamp, 0.0));
  EXPECT_TRUE(cam.detect(mono8_msg(128, 160, "cam_z_optical", ros::Time(0))));
}

void expect_finite(const jfd3_ros::DetectionArray& a, const std::string& what) {
  for (const auto& d : a.detections) {
    EXPECT_TRUE(std::isfinite(d.score) && std::isfinite(d.x_min) && std::isfinite(d.y_min) &&
                std::isfinite(d.x_max) && std::isfinite(d.y_max))
        << what;
  }
}

TEST_F(Fault, BlankAndSaturated16BitFramesAreProcessed) {
  Camera& cam = faults->z;
  ASSERT_TRUE(cam.wait_for_detector());
  const std::string status = "cam_z/detector: detector";
  const DiagnosticStatus before =
      faults->diagnostics.wait_for(status, [](const DiagnosticStatus&) { return true; });
  ASSERT_FALSE(before.name.empty());
  struct Case {
    std::string what;
    cv::Mat m;
  };
  cv::Mat two_levels(256, 320, CV_16UC1, cv::Scalar(0));
  two_levels(cv::Rect(100, 80, 20, 10)).setTo(65535);
  const std::vector<Case> cases = {
      {"all zero", cv::Mat(256, 320, CV_16UC1, cv::Scalar(0))},
      {"all 65535", cv::Mat(256, 320, CV_16UC1, cv::Scalar(65535))},
      {"0 and 65535 only", two_levels},
  };
  for (const auto& c : cases) {
    for (const char* enc : {"mono16", "16UC1"}) {
      const auto a = cam.detect(to_msg(c.m, enc, "cam_z_optical", ros::Time(0)));
      ASSERT_TRUE(a) << c.what << " " << enc << ": no array";
      expect_sane_array(*a, 320, 256, 0.0f);
      expect_finite(*a, c.what);
    }
  }
  const double processed = Diagnostics::number(before, "frames processed");
  const DiagnosticStatus s = faults->diagnostics.wait_for(status, [&](const DiagnosticStatus& d) {
    return Diagnostics::number(d, "frames processed") >= processed + 6;
  });
  ASSERT_FALSE(s.name.empty());
  EXPECT_EQ(Diagnostics::number(s, "frames rejected"),
            Diagnostics::number(before, "frames rejected"))
      << "refused: " << Diagnostics::value(s, "last error");
}

TEST_F(Fault, SizeChangingEveryFrameKeepsMemoryBounded) {
  Camera& cam = faults->z;
  ASSERT_TRUE(cam.wait_for_detector());
  const int pid = node_pid("/manager");
  ASSERT_GT(pid, 0);
  // Three rounds of 10 model input sizes each (multiples of 32, so each frame size is its own
  // input size), none repeated. The largest comes first, so that later rounds stay under its
  // high-water mark; a model that kept a plan per size would grow round after round instead.
  std::vector<cv::Size> sizes = {{320, 256}};
  for (int w = 96; w <= 320; w += 32)
    for (int h = 64; h <= 256; h += 32)
      if (!(w == 320 && h == 256)) sizes.emplace_back(w, h);
  cv::RNG rng(3);
  for (size_t i = sizes.size() - 1; i > 1; --i)
    std::swap(sizes[i], sizes[1 + static_cast<size_t>(rng.uniform(0, static_cast<int>(i)))]);
  size_t next = 0;
  auto round = [&] {
    for (int i = 0; i < 10; ++i, ++next) {
      const int w = sizes[next].width, h = sizes[next].height;
      const auto a = cam.detect(mono8_msg(h, w, "cam_z_optical", ros::Time(0), i), 60.0);
      EXPECT_TRUE(a) << w << "x" << h;
      if (a) expect_sane_array(*a, static_cast<uint32_t>(w), static_cast<uint32_t>(h), 0.0f);
    }
    return static_cast<double>(rss_kb(pid));
  };
  const double base = static_cast<double>(rss_kb(pid));
  const double r1 = round();
  const double r2 = round();
  const double r3 = round();
  std::printf("manager RSS: %.0f kB before, %.0f / %.0f / %.0f kB after each round of 10 sizes\n",
              base, r1, r2, r3);
  EXPECT_LE(r3 - r1, 16384.0) << "memory grows with the number of sizes seen";
}

// The standalone node in a process of its own, interrupted while it processes a stream.
void expect_clean_exit_on(int sig) {
  const std::string model = ros::NodeHandle("~").param<std::string>("model", "");
  char exe[4096] = {0};
  ASSERT_GT(::readlink("/proc/self/exe", exe, sizeof(exe) - 1), 0);
  const std::string bin = std::string(exe).substr(0, std::string(exe).rfind('/')) + "/detector";
  const std::string ns = "/cam_sig" + std::to_string(sig);
  const std::string log =
      "/tmp/jfd3_signal_" + std::to_string(::getpid()) + "_" + std::to_string(sig) + ".log";
  std::vector<std::string> args = {
      bin,           "__name:=detector",     "__ns:=" + ns, "image:=image_raw", "_model:=" + model,
      "_threads:=1", "_score_threshold:=0.0"};
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(&a[0]);
  argv.push_back(nullptr);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 1, log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  posix_spawn_file_actions_adddup2(&actions, 1, 2);
  pid_t pid = 0;
  ASSERT_EQ(posix_spawn(&pid, bin.c_str(), &actions, nullptr, argv.data(), environ), 0) << bin;
  posix_spawn_file_actions_destroy(&actions);

  ros::NodeHandle nh;
  Camera cam(nh, ns);
  ASSERT_TRUE(cam.wait_for_detector(120.0)) << "the node never came up; log: " << log;
  std::atomic<bool> streaming{true};
  std::thread stream([&] {
    ros::WallRate rate(30.0);
    while (streaming) {
      cam.image_pub_.publish(mono8_msg(256, 320, "cam_sig_optical", cam.unique_stamp()));
      rate.sleep();
    }
  });
  // Processing: arrays come while frames keep arriving.
  const bool processing =
      wait_until(cam.mutex(), cam.cv(), kTimeout, [&] { return cam.arrays_locked().size() >= 3; });
  EXPECT_TRUE(processing) << "no arrays from the node; log: " << log;
  const ros::WallTime t0 = ros::WallTime::now();
  ::kill(pid, sig);
  int wstatus = 0;
  pid_t done = 0;
  while ((done = ::waitpid(pid, &wstatus, WNOHANG)) == 0 &&
         (ros::WallTime::now() - t0).toSec() < 20)
    ros::WallDuration(0.02).sleep();
  const double took = (ros::WallTime::now() - t0).toSec();
  streaming = false;
  stream.join();
  if (done == 0) {
    ::kill(pid, SIGKILL);
    ::waitpid(pid, &wstatus, 0);
    FAIL() << "signal " << sig << ": the node hung (killed after 20 s); log: " << log;
  }
  EXPECT_TRUE(WIFEXITED(wstatus)) << "signal " << sig << ": ended by signal "
                                  << (WIFSIGNALED(wstatus) ? WTERMSIG(wstatus) : 0)
                                  << "; log: " << log;
  if (WIFEXITED(wstatus)) {
    EXPECT_EQ(WEXITSTATUS(wstatus), 0) << "log: " << log;
  }
  std::printf("signal %d during processing: exit after %.2f s, status %d\n", sig, took, wstatus);
  const std::string text = read_file(log);
  EXPECT_EQ(text.find("terminate called"), std::string::npos) << text;
  EXPECT_EQ(text.find("Segmentation"), std::string::npos) << text;
}

TEST_F(Fault, SigintDuringProcessingShutsDownCleanly) { expect_clean_exit_on(SIGINT); }
TEST_F(Fault, SigtermDuringProcessingShutsDownCleanly) { expect_clean_exit_on(SIGTERM); }

// ----- simtime.test -----------------------------------------------------------------------------
// /use_sim_time is set and this test is the clock: it ticks /clock at ~100 Hz of wall time and
// then sets it back 30 s, as `rosbag play --loop --clock` does at the end of a bag.

TEST(SimTime, ClockGoingBackwardsKeepsDetectionsAndDiagnostics) {
  ros::NodeHandle nh;
  ros::Publisher clock_pub = nh.advertise<rosgraph_msgs::Clock>("/clock", 10);
  std::atomic<int64_t> sim_ns{static_cast<int64_t>(1600000100) * 1000000000};
  std::atomic<bool> ticking{true};
  std::thread clock([&] {
    while (ticking) {
      rosgraph_msgs::Clock c;
      c.clock.fromNSec(static_cast<uint64_t>(sim_ns.load()));
      clock_pub.publish(c);
      sim_ns += 10000000;
      ros::WallDuration(0.01).sleep();
    }
  });
  Diagnostics diag(nh);
  Camera cam(nh, "/cam_t");
  tf2_ros::StaticTransformBroadcaster static_tf;
  geometry_msgs::TransformStamped t;
  t.header.frame_id = "base_link";
  t.child_frame_id = "cam_t_optical";
  tf2::Quaternion q;
  parent_from_optical(0.0, 0.0).getRotation(q);
  t.transform.rotation.x = q.x();
  t.transform.rotation.y = q.y();
  t.transform.rotation.z = q.z();
  t.transform.rotation.w = q.w();
  static_tf.sendTransform(t);
  cam.info_pub_.publish(camera_info("cam_t_optical", 320, 256, 300, 300, 160, 128));
  ASSERT_TRUE(cam.wait_for_detector());
  const std::string status = "cam_t/detector: detector";
  auto frame = [&] {
    auto msg = mono8_msg(256, 320, "cam_t_optical", ros::Time().fromNSec(sim_ns.load()), 5);
    return cam.detect(msg);
  };
  jfd3_ros::DetectionArrayConstPtr a;
  for (int i = 0; i < 50 && (!a || a->bearing_source != "target"); ++i) a = frame();
  ASSERT_TRUE(a);
  EXPECT_EQ(a->bearing_source, "target");
  const DiagnosticStatus before = diag.wait_for(status, [](const DiagnosticStatus& s) {
    return Diagnostics::number(s, "frames processed") >= 1;
  });
  ASSERT_FALSE(before.name.empty());

  // The loop: the clock goes back 30 s, and frames with it.
  sim_ns -= static_cast<int64_t>(30) * 1000000000;
  ros::WallDuration(0.2).sleep();
  const auto b = frame();
  ASSERT_TRUE(b) << "no detections after the clock went back";
  expect_same_detections(*a, *b, "the same frame after the clock went back");
  EXPECT_LT(b->header.stamp, a->header.stamp);
  std::printf("after the jump back: bearing source %s, stamp-to-publish %.1f ms\n",
              b->bearing_source.c_str(), b->stamp_to_publish_ms);
  EXPECT_EQ(b->bearing_source, "target") << "the static transform survives the jump";
  // The diagnostics carry on at once (diagnostic_updater alone would wait 30 s of sim time).
  const double processed = Diagnostics::number(before, "frames processed");
  const DiagnosticStatus after = diag.wait_for(
      status,
      [&](const DiagnosticStatus& s) {
        return Diagnostics::number(s, "frames processed") > processed;
      },
      5.0);
  EXPECT_FALSE(after.name.empty()) << "no diagnostics report within 5 s after the clock went back";
  for (int i = 0; i < 3; ++i) EXPECT_TRUE(frame()) << "detections stopped after the jump";
  ticking = false;
  clock.join();
}

}  // namespace

int main(int argc, char** argv) {
  ::testing::InitGoogleTest(&argc, argv);
  ros::init(argc, argv, "test_ros_reliability");
  ros::AsyncSpinner spinner(2);
  spinner.start();
  const int rc = RUN_ALL_TESTS();
  delete soak;
  ros::shutdown();
  return rc;
}
