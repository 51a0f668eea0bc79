// The shipped model (models/jfd3_n.safetensors) gives the same detections in the C++ engine as in
// the PyTorch model it was trained as (issue 6). The expected detections are PyTorch's, on every
// 10th frame of the bundled val clip, written with the model file's fingerprint by
//
//   cd training && /usr/bin/python3 -m jfd3.detect --model ../models/jfd3_n.safetensors
//     --video ../test/fixtures/IR_DRONE_025.mp4 --video-step 10
//     --reference-out ../test/fixtures/jfd3_n_torch_reference.json        (one command line)
//
// A retrained model without a new reference fails the first test, which says so.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <fstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "jfd3/data/coco_eval.h"
#include "jfd3/detector.h"
#include "jfd3_ros/parameters.h"  // the node's default threshold (a header-only default)

using nlohmann::json;

namespace {

const std::string kModel = std::string(JFD3_SOURCE_DIR) + "/models/jfd3_n.safetensors";
const std::string kReference =
    std::string(JFD3_SOURCE_DIR) + "/test/fixtures/jfd3_n_torch_reference.json";
const std::string kClip = std::string(JFD3_SOURCE_DIR) + "/test/fixtures/IR_DRONE_025.mp4";

// Tolerances for float32 engines that sum in different orders (the whole-graph parity test on
// the reference weights sees 2.4e-5 in score and 2.2e-3 px at 512x640; at 256x320 it is smaller).
constexpr float kScoreTol = 1e-3f;
constexpr float kBoxTol = 0.05f;  // px
// Detections near the reference's cut-off (score 0.01) may fall either side of it: a C++
// detection must be found in the reference only above kCheckedScore, and vice versa.
constexpr float kCheckedScore = 0.05f;

std::string fnv1a64(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  uint64_t h = 0xCBF29CE484222325ull;
  char buf[1 << 16];
  while (in.read(buf, sizeof buf) || in.gcount() > 0) {
    for (std::streamsize i = 0; i < in.gcount(); ++i) {
      h = (h ^ static_cast<unsigned char>(buf[i])) * 0x100000001B3ull;
    }
  }
  char hex[17];
  std::snprintf(hex, sizeof hex, "%016llx", static_cast<unsigned long long>(h));
  return hex;
}

json reference() {
  std::ifstream in(kReference);
  return json::parse(in);
}

struct Match {
  float score_diff = 0.0f, box_diff = 0.0f;
  bool found = false;
};

// Among the detections of `pool` of class `cls` whose score is within kScoreTol of `score`, the
// one closest in box to `box`. Matching on score first keeps near-duplicate boxes (the decoder
// has no NMS) from being matched to the wrong twin.
template <typename Get>
Match closest(int cls, const float box[4], float score, std::size_t n, Get get) {
  Match best;
  float best_box = INFINITY;
  for (std::size_t i = 0; i < n; ++i) {
    float other[4], other_score;
    int other_cls;
    get(i, other, other_score, other_cls);
    if (other_cls != cls || std::fabs(other_score - score) > kScoreTol) continue;
    float d = 0.0f;
    for (int k = 0; k < 4; ++k) d = std::max(d, std::fabs(other[k] - box[k]));
    if (d < best_box) {
      best_box = d;
      best = Match{std::fabs(other_score - score), d, true};
    }
  }
  return best;
}

TEST(ShippedModel, ReferenceIsOfThisModel) {
  EXPECT_EQ(reference()["model_fnv1a64"].get<std::string>(), fnv1a64(kModel))
      << "models/jfd3_n.safetensors changed since the PyTorch reference was written: regenerate "
         "test/fixtures/jfd3_n_torch_reference.json with the command at the top of this file";
}

TEST(ShippedModel, SameDetectionsAsPyTorch) {
  const json ref = reference();
  jfd3::DetectorOptions opt;
  opt.model_path = kModel;
  opt.threads = 2;
  jfd3::Detector det(opt);
  EXPECT_EQ(det.model_info().arch, "jfd3-n");

  cv::VideoCapture cap(kClip);
  ASSERT_TRUE(cap.isOpened());
  const int step = ref["video_step"].get<int>();
  std::vector<cv::Mat> frames;
  cv::Mat frame, grey;
  for (int k = 0; cap.read(frame); ++k) {
    if (k % step) continue;
    cv::cvtColor(frame, grey, cv::COLOR_BGR2GRAY);  // as jfd3_detect and jfd3.detect read IR videos
    frames.push_back(grey.clone());
  }
  ASSERT_EQ(frames.size(), ref["frames"].size());

  jfd3::DetectionResult r;
  float worst_score = 0.0f, worst_box = 0.0f;
  int checked = 0;    // PyTorch detections compared
  float best = 0.0f;  // the best score compared (printed: what the model makes of the clip)
  for (std::size_t f = 0; f < frames.size(); ++f) {
    const json& expected = ref["frames"][f]["detections"];
    det.detect(frames[f], r);
    auto get_ref = [&](std::size_t i, float b[4], float& s, int& c) {
      for (int k = 0; k < 4; ++k) b[k] = expected[i]["box"][k].get<float>();
      s = expected[i]["score"].get<float>();
      c = expected[i]["label"].get<int>();
    };
    auto get_cpp = [&](std::size_t i, float b[4], float& s, int& c) {
      const jfd3::Detection& d = r.detections[i];
      b[0] = d.x_min, b[1] = d.y_min, b[2] = d.x_max, b[3] = d.y_max;
      s = d.score;
      c = d.class_id;
    };
    // Both lists are a top 100: a detection scoring near the 100th of either may be in one list
    // and not the other, so only detections clearly above that cut-off are compared.
    float cutoff = kCheckedScore;
    if (r.detections.size() >= static_cast<std::size_t>(opt.max_detections)) {
      cutoff = std::max(cutoff, r.detections.back().score + kScoreTol);
    }
    if (expected.size() >= static_cast<std::size_t>(opt.max_detections)) {
      cutoff = std::max(cutoff, expected.back()["score"].get<float>() + kScoreTol);
    }
    // Every confident PyTorch detection is in the engine's output ...
    for (std::size_t i = 0; i < expected.size(); ++i) {
      float b[4], s;
      int c;
      get_ref(i, b, s, c);
      if (s < cutoff) continue;
      const Match m = closest(c, b, s, r.detections.size(), get_cpp);
      ASSERT_TRUE(m.found) << "frame " << ref["frames"][f]["frame"] << ": PyTorch detection " << i
                           << " (class " << c << ", score " << s << ") missing in the engine";
      EXPECT_LE(m.score_diff, kScoreTol) << "frame " << ref["frames"][f]["frame"] << " det " << i;
      EXPECT_LE(m.box_diff, kBoxTol) << "frame " << ref["frames"][f]["frame"] << " det " << i;
      worst_score = std::max(worst_score, m.score_diff);
      worst_box = std::max(worst_box, m.box_diff);
      ++checked;
      best = std::max(best, s);
    }
    // ... and every confident engine detection is in PyTorch's.
    for (std::size_t i = 0; i < r.detections.size(); ++i) {
      float b[4], s;
      int c;
      get_cpp(i, b, s, c);
      if (s < cutoff) continue;
      EXPECT_TRUE(closest(c, b, s, expected.size(), get_ref).found)
          << "frame " << ref["frames"][f]["frame"] << ": engine detection " << i << " (class " << c
          << ", score " << s << ") not in PyTorch's";
    }
  }
  // The comparison must have compared something. (How good the model is, is the model card's
  // business: models/README.md.)
  EXPECT_GT(checked, 0);
  std::printf(
      "compared %d detections >= %.2f over %zu frames (best score %.3f): worst |score diff| "
      "%.2e, worst box diff %.2e px\n",
      checked, kCheckedScore, frames.size(), best, worst_score, worst_box);
}

// The nodelet's default score threshold and NMS (include/jfd3_ros/parameters.h) must let the
// default model report the drone: this model's scores stay under 0.45, and with the former default
// of 0.5 a user running the node saw no detection at all. On every 10th frame of the bundled clip
// (sharp, as the camera gives it), the drone (its val.json box,
// test/fixtures/IR_DRONE_025.labels.json) must be among the detections at that threshold with IoU
// >= 0.5 in at least 80 % of the frames, and the boxes that are not the drone must stay fewer than
// the frames. Measured: found in 28 of the 31 frames (31 without NMS, none at 0.5), 7 other boxes.
TEST(ShippedModel, TheNodesDefaultThresholdReportsTheDrone) {
  jfd3::DetectorOptions opt;
  opt.model_path = kModel;
  opt.threads = 2;
  opt.score_threshold = static_cast<float>(jfd3_ros::DetectorParams{}.score_threshold);
  opt.nms_iou = static_cast<float>(jfd3_ros::DetectorParams{}.nms_iou);
  jfd3::Detector det(opt);
  std::ifstream in(std::string(JFD3_SOURCE_DIR) + "/test/fixtures/IR_DRONE_025.labels.json");
  const json boxes = json::parse(in)["videos"][0]["frames"];  // per frame: [[x, y, w, h, class]]

  cv::VideoCapture cap(kClip);
  ASSERT_TRUE(cap.isOpened());
  cv::Mat frame, grey;
  jfd3::DetectionResult r;
  int frames = 0, found = 0, others = 0;
  for (int k = 0; cap.read(frame); ++k) {
    if (k % 10) continue;
    cv::cvtColor(frame, grey, cv::COLOR_BGR2GRAY);
    det.detect(grey, r);
    ++frames;
    bool hit = false;
    for (const jfd3::Detection& d : r.detections) {
      bool is_drone = false;
      const double box[4] = {d.x_min, d.y_min, d.x_max - d.x_min, d.y_max - d.y_min};
      for (const json& b : boxes[k]) {
        const double target[4] = {b[0], b[1], b[2], b[3]};
        is_drone |= b[4] == 0 && d.class_id == 0 && jfd3::data::box_iou(box, target, false) >= 0.5;
      }
      hit |= is_drone;
      others += !is_drone;
    }
    found += hit;
  }
  std::printf("threshold %.2f: drone found in %d of %d frames, %d other boxes\n",
              opt.score_threshold, found, frames, others);
  ASSERT_GT(frames, 0);
  EXPECT_GE(found, 0.8 * frames);
  EXPECT_LT(others, frames);
}

}  // namespace
