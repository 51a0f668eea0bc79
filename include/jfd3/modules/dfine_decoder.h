// The D-FINE decoder for N (jfd3_spec.md §2.6) and the post-processor (§2.7).
// Weights under "decoder.".
//
//   P4 [128,h4,w4], P5 [128,h5,w5] -> logits [Q, C], boxes [Q, 4] (cx, cy, w, h in [0, 1])
// with Q = min(300, h4·w4 + h5·w5): encoder-side query selection (top-Q), 3 decoder layers
// (self-attention, deformable cross-attention over both levels, gate, FFN), fine-grained
// distribution refinement and LQE on the last layer. Anchors and the valid mask are per-size
// tables built in prepare(). Activation of the MLPs/FFN/LQE: SiLU (DEIM) or ReLU (D-FINE),
// from the model metadata. Trace names: "dec.memory", "dec.enc_output", "dec.enc_logits",
// "dec.topk_idx" (indices as float), "dec.ref0", "dec.content", "dec.r_init",
// "dec.layer{i}.t", "dec.layer{i}.corners", "dec.layer{i}.box", "dec.logits", "dec.boxes".
#pragma once

#include <memory>
#include <vector>

#include "jfd3/kernels/activation.h"
#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/trace.h"
#include "jfd3/weights.h"

namespace jfd3 {

class DfineDecoder {
 public:
  DfineDecoder();
  ~DfineDecoder();
  DfineDecoder(DfineDecoder&&) noexcept;
  DfineDecoder& operator=(DfineDecoder&&) noexcept;

  // w.prefix() == "decoder."; the class count is read from dec_score_head.2.weight [C, 128].
  void load(const Weights& w, Act activation = Act::kSiLU);
  int64_t num_classes() const;
  void prepare(int64_t h4, int64_t w4, int64_t h5, int64_t w5);
  int64_t num_queries() const;  // Q for the prepared size
  // logits [Q, C], boxes [Q, 4].
  void forward(ConstTensorView p4, ConstTensorView p5, Tensor& logits, Tensor& boxes,
               ThreadPool& pool, Trace* trace = nullptr) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// One post-processed detection, box in pixels of an image of size (image_w, image_h).
struct RawDetection {
  float x1, y1, x2, y2;
  float score;
  int class_id;
};

// Focal-mode post-processing (spec §2.7): scores = σ(logits) flattened query-major, the top
// `max_detections` (descending score; ties by lower flat index), label = index mod C, boxes
// cxcywh -> xyxy scaled by (image_w, image_h). No NMS. Trace names "post.scores", "post.labels",
// "post.boxes". `out` keeps its capacity across calls.
void postprocess(ConstTensorView logits, ConstTensorView boxes, float image_w, float image_h,
                 int64_t max_detections, std::vector<RawDetection>& out, Trace* trace = nullptr);

// Optional greedy non-maximum suppression over `dets` (sorted by descending score, as
// postprocess leaves them): a detection is dropped when its IoU with a kept one of the same
// class exceeds `iou`; stops once `max_keep` are kept. In place, order kept, no allocation. Not
// part of the paper's protocol (DETR-style decoders are trained not to need it); an under-trained
// model repeats its boxes, and a user tracking one drone wants one box per target.
void suppress_overlaps(std::vector<RawDetection>& dets, float iou, int64_t max_keep);

}  // namespace jfd3
