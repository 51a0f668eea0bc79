// Focal-mode post-processor (jfd3_spec.md §2.7):
//
//   s = σ(logits) flattened query-major (index = q·C + c)          [Q·C]
//   top-K of s, K = min(max_detections, Q·C), descending, ties by lower index
//   label = index mod C, query = index div C
//   box = (cx − w/2, cy − h/2, cx + w/2, cy + h/2) · (W, H, W, H)   pixels of the image as received
//   with w, h clamped at 0: FDR can predict an inverted box (left and right distances that
//   overlap), which is reported as a zero-width (or zero-height) box at its centre, never with
//   x2 < x1 (jfd3_eval and COCO tools reject negative sizes). The PyTorch model does the same.
//
// No NMS and no score threshold. The ranking runs inside `out` itself (every flat index gets an
// entry, a partial sort brings the best K to the front, then `out` shrinks to K), so once `out`
// has seen Q·C entries the call allocates nothing.
#include <algorithm>
#include <cmath>

#include "jfd3/error.h"
#include "jfd3/modules/dfine_decoder.h"

namespace jfd3 {

void postprocess(ConstTensorView logits, ConstTensorView boxes, float image_w, float image_h,
                 int64_t max_detections, std::vector<RawDetection>& out, Trace* trace) {
  if (logits.rank() != 2 || boxes.rank() != 2 || boxes.dim(1) != 4 ||
      boxes.dim(0) != logits.dim(0) || max_detections < 0) {
    throw Error("postprocess", "logits " + logits.shape().str() + " and boxes " +
                                   boxes.shape().str() + " are not [Q, C] and [Q, 4]");
  }
  const int64_t c = logits.dim(1), n = logits.numel();
  const int64_t k = std::min(max_detections, n);

  // While ranking, class_id holds the flat index q·C + c.
  out.resize(n);
  for (int64_t i = 0; i < n; ++i) {
    out[i].score = 1.0f / (1.0f + std::exp(-logits[i]));
    out[i].class_id = static_cast<int>(i);
  }
  // The strict order of topk(): higher score first, NaN last, then the lower flat index.
  const auto ranks_before = [](const RawDetection& a, const RawDetection& b) {
    if (a.score > b.score) return true;
    if (a.score < b.score) return false;
    const bool na = std::isnan(a.score), nb = std::isnan(b.score);
    if (na != nb) return nb;
    return a.class_id < b.class_id;
  };
  std::partial_sort(out.begin(), out.begin() + k, out.end(), ranks_before);
  out.resize(k);

  for (RawDetection& d : out) {
    const int64_t flat = d.class_id;
    const int64_t q = flat / c;
    const float* b = boxes.row(q);
    d.class_id = static_cast<int>(flat - q * c);
    const float w = std::max(b[2], 0.0f), h = std::max(b[3], 0.0f);
    d.x1 = (b[0] - 0.5f * w) * image_w;
    d.y1 = (b[1] - 0.5f * h) * image_h;
    d.x2 = (b[0] + 0.5f * w) * image_w;
    d.y2 = (b[1] + 0.5f * h) * image_h;
  }

  if (trace != nullptr) {
    Tensor scores(Shape{k}), labels(Shape{k}), xyxy(Shape{k, 4});
    for (int64_t j = 0; j < k; ++j) {
      scores[j] = out[j].score;
      labels[j] = float(out[j].class_id);
      xyxy[j * 4 + 0] = out[j].x1;
      xyxy[j * 4 + 1] = out[j].y1;
      xyxy[j * 4 + 2] = out[j].x2;
      xyxy[j * 4 + 3] = out[j].y2;
    }
    trace_put(trace, "post.scores", scores);
    trace_put(trace, "post.labels", labels);
    trace_put(trace, "post.boxes", xyxy);
  }
}

namespace {

float iou_of(const RawDetection& a, const RawDetection& b) {
  const float iw = std::max(0.0f, std::min(a.x2, b.x2) - std::max(a.x1, b.x1));
  const float ih = std::max(0.0f, std::min(a.y2, b.y2) - std::max(a.y1, b.y1));
  const float inter = iw * ih;
  const float uni = (a.x2 - a.x1) * (a.y2 - a.y1) + (b.x2 - b.x1) * (b.y2 - b.y1) - inter;
  return uni > 0.0f ? inter / uni : 0.0f;
}

}  // namespace

void suppress_overlaps(std::vector<RawDetection>& dets, float iou, int64_t max_keep) {
  // dets[0, kept) are the survivors so far; each candidate is compared with them only.
  std::size_t kept = 0;
  for (std::size_t i = 0; i < dets.size() && static_cast<int64_t>(kept) < max_keep; ++i) {
    bool overlaps = false;
    for (std::size_t j = 0; j < kept && !overlaps; ++j) {
      overlaps = dets[j].class_id == dets[i].class_id && iou_of(dets[j], dets[i]) > iou;
    }
    if (!overlaps) dets[kept++] = dets[i];
  }
  dets.resize(kept);
}

}  // namespace jfd3
