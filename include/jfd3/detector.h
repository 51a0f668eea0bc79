// jfd3::Detector: a camera frame in, UAV detections out, in the frame's pixel coordinates.
//
//   Detector det(DetectorOptions{.model_path = "models/jfd3_n.safetensors", .threads = 2});
//   DetectionResult r;
//   det.detect(frame, r);   // frame: cv::Mat 8-bit grey/BGR, 16-bit grey or float grey
//
// One explicit thread pool (options.threads, default all cores). The model is prepared for each
// new input size (tables and scratch built once); while the size repeats, detect() makes no heap
// allocation (the result's vector keeps its capacity). Not thread-safe: one caller at a time.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "jfd3/model.h"
#include "jfd3/modules/dfine_decoder.h"
#include "jfd3/preprocess.h"
#include "jfd3/thread_pool.h"

namespace jfd3 {

struct DetectorOptions {
  std::string model_path;
  int threads = 0;               // 0 = all hardware threads
  float score_threshold = 0.0f;  // detections below are dropped
  int max_detections = 100;      // top-K after sorting by score (the model gives at most 300)
  // Greedy per-class NMS at this IoU before the top-K (0 = off, the paper's protocol): see
  // suppress_overlaps in modules/dfine_decoder.h.
  float nms_iou = 0.0f;
  // The conv and linear GEMMs in float32, or in bf16 on AVX512-BF16 CPUs (faster; its AP cost on
  // the blurred benchmark is in docs/performance.md). Unsupported here: the constructor throws.
  Precision precision = Precision::kFloat32;
  PreprocessOptions preprocess;
};

struct Detection {
  float x_min, y_min, x_max, y_max;  // frame pixels, clipped to the frame
  float score;                       // [0, 1]
  int class_id;
};

struct DetectionResult {
  std::vector<Detection> detections;  // descending score
  StageTimes times;
  int64_t frame_w = 0, frame_h = 0;  // the frame as given
  int64_t input_w = 0, input_h = 0;  // the model input it became
};

class Detector {
 public:
  // Loads and checks the model; throws jfd3::Error with the path and the reason.
  explicit Detector(const DetectorOptions& options);
  ~Detector();

  const ModelInfo& model_info() const { return model_.info(); }
  const DetectorOptions& options() const { return options_; }
  int threads() const { return pool_.size(); }
  // Thresholds and stretch may change between frames (dynamic reconfigure).
  void set_score_threshold(float t) { options_.score_threshold = t; }
  void set_max_detections(int n) { options_.max_detections = n; }
  void set_nms_iou(float iou) { options_.nms_iou = iou; }
  void set_preprocess(const PreprocessOptions& p) {
    options_.preprocess = p;
    pre_.set_options(p);
  }

  // Throws jfd3::Error for a frame it cannot use (empty, oversized, unsupported format, NaN);
  // the detector stays usable.
  void detect(const cv::Mat& frame, DetectionResult& result);

 private:
  DetectorOptions options_;
  ThreadPool pool_;
  Jfd3Model model_;
  Preprocessor pre_;
  Tensor input_;
  std::vector<RawDetection> raw_;
};

}  // namespace jfd3
