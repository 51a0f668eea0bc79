#include "jfd3/detector.h"

#include <algorithm>
#include <chrono>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

using Clock = std::chrono::steady_clock;

// The most (query, class) pairs postprocess keeps: D-FINE's 300, as many as the decoder's queries
// (dfine_decoder.h). It bounds max_detections, and NMS runs over that many before the top-K.
constexpr int kMaxCandidates = 300;

double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

}  // namespace

Detector::Detector(const DetectorOptions& options)
    : options_(options),
      pool_(options.threads),
      model_(Jfd3Model::load(options.model_path, options.precision)),
      pre_(options.preprocess) {
  raw_.reserve(kMaxCandidates);
}

Detector::~Detector() = default;

void Detector::detect(const cv::Mat& frame, DetectionResult& result) {
  result.detections.clear();
  result.times = StageTimes{};
  auto t0 = Clock::now();
  const InputMapping map = pre_.run(frame, input_);
  result.frame_w = frame.cols;
  result.frame_h = frame.rows;
  result.input_h = input_.dim(1);
  result.input_w = input_.dim(2);
  model_.prepare(result.input_h, result.input_w);  // no-op while the size repeats
  result.times.preprocess = ms_since(t0);

  model_.forward(input_, pool_, &result.times);

  t0 = Clock::now();
  const int64_t k = std::max(0, std::min<int>(options_.max_detections, kMaxCandidates));
  const bool nms = options_.nms_iou > 0.0f && options_.nms_iou < 1.0f;
  // With NMS the top-K is taken after suppression, from the best kMaxCandidates.
  postprocess(model_.logits(), model_.boxes(), static_cast<float>(result.input_w),
              static_cast<float>(result.input_h), nms ? kMaxCandidates : k, raw_);
  if (nms) suppress_overlaps(raw_, options_.nms_iou, k);
  result.detections.reserve(static_cast<std::size_t>(k));  // allocates on the first frame only
  const float fw = static_cast<float>(frame.cols), fh = static_cast<float>(frame.rows);
  for (const RawDetection& r : raw_) {
    if (r.score < options_.score_threshold) break;  // raw_ is sorted by descending score
    Detection d;
    d.x_min = std::clamp(static_cast<float>(r.x1 * map.scale_x + map.offset_x), 0.0f, fw);
    d.y_min = std::clamp(static_cast<float>(r.y1 * map.scale_y + map.offset_y), 0.0f, fh);
    d.x_max = std::clamp(static_cast<float>(r.x2 * map.scale_x + map.offset_x), 0.0f, fw);
    d.y_max = std::clamp(static_cast<float>(r.y2 * map.scale_y + map.offset_y), 0.0f, fh);
    d.score = r.score;
    d.class_id = r.class_id;
    result.detections.push_back(d);
  }
  result.times.postprocess = ms_since(t0);
}

}  // namespace jfd3
