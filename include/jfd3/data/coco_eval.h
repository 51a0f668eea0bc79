// COCO bounding-box evaluation with pycocotools' definitions (COCOeval, iouType "bbox").
//
// Per image and category (evaluate):
//   - detections are sorted by descending score, ties kept in input order (a stable sort, as
//     pycocotools' mergesort argsort), and cut to the last maxDets (100);
//   - IoU of boxes; against a crowd GT it is intersection / detection area;
//   - a GT is "ignored" in an area range if it is crowd or its area (the "area" field) lies
//     outside [lo, hi] (both ends inclusive); ignored GTs are sorted last;
//   - greedy matching per IoU threshold t: each detection, in score order, takes the unmatched
//     GT (crowd GTs may be taken again) with the highest IoU >= t, a later GT winning a tie, and
//     never moves on from a regular GT to an ignored one; a detection matched to an ignored GT is
//     ignored, and an unmatched detection whose area w*h lies outside the range is ignored.
// Over a set of images (accumulate), per category, area range and maxDets M:
//   - each image's first M detections are pooled in image-id order and stably sorted by score;
//   - TP/FP cumulated, recall = TP / (non-ignored GTs), precision = TP / (TP + FP + eps), made
//     non-increasing from the right, read at the recall thresholds 0:.01:1 by the first recall
//     >= threshold (0 past the last); recall = the final recall;
//   - precision/recall stay -1 where the category has no non-ignored GT in those images.
// Summaries average the entries > -1 over thresholds, recall points and categories, so "all
// classes" is the mean over the categories that have GT; -1 when there is none.
//
// Deviations from pycocotools, all at inputs where it fails or misbehaves:
//   - an empty result list evaluates (AP 0 where there is GT); pycocotools' loadRes raises;
//   - a GT with id 0 is matched like any other; pycocotools tests matches by "id > 0" and so
//     counts a detection matched to GT id 0 as a false positive;
//   - a GT annotation without "area" uses w*h (pycocotools raises KeyError).
#pragma once

#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "jfd3/data/coco.h"

namespace jfd3 {
namespace data {

struct EvalParams {
  std::vector<double> iou_thrs;                      // np.linspace(.5, .95, 10)
  std::vector<double> rec_thrs;                      // np.linspace(0, 1, 101)
  std::vector<int> max_dets;                         // {1, 10, 100}
  std::vector<std::pair<double, double>> area_rngs;  // all, small, medium, large
  std::vector<std::string> area_labels;

  // pycocotools' defaults, thresholds bit-identical to numpy's linspace.
  static EvalParams coco();
};

// Evaluation of each (category, area range, image) with the last maxDets; accumulate over any
// subset of images afterwards (a per-image result does not depend on the other images).
class CocoEvaluator {
 public:
  // Precision [T][R][K][A][M] and recall [T][K][A][M] over a set of images, -1 where undefined.
  struct Accumulated {
    int T = 0, R = 0, K = 0, A = 0, M = 0;
    std::vector<double> precision;
    std::vector<double> recall;
    double& p(int t, int r, int k, int a, int m) {
      return precision[(((static_cast<size_t>(t) * R + r) * K + k) * A + a) * M + m];
    }
    double p(int t, int r, int k, int a, int m) const {
      return precision[(((static_cast<size_t>(t) * R + r) * K + k) * A + a) * M + m];
    }
    double& rc(int t, int k, int a, int m) {
      return recall[((static_cast<size_t>(t) * K + k) * A + a) * M + m];
    }
    double rc(int t, int k, int a, int m) const {
      return recall[((static_cast<size_t>(t) * K + k) * A + a) * M + m];
    }
  };

  // Runs the per-image evaluation. Categories are those of `gt` (sorted by id, as pycocotools'
  // getCatIds); detections of other categories are ignored.
  CocoEvaluator(const CocoDataset& gt, const std::vector<CocoAnnotation>& dt,
                EvalParams params = EvalParams::coco());

  // Over the images with these ids, in any order (an id that is not an image of `gt` throws).
  Accumulated accumulate(const std::vector<int64_t>& image_ids) const;
  // Over every image of the ground truth.
  Accumulated accumulate_all() const;

  const EvalParams& params() const { return params_; }
  const std::vector<int64_t>& category_ids() const { return cat_ids_; }

 private:
  struct ImageEval {
    bool present = false;             // false: no GT and no detection (pycocotools' None)
    std::vector<double> dt_scores;    // [D], sorted descending
    std::vector<uint8_t> dt_matched;  // [T][D]
    std::vector<uint8_t> dt_ignored;  // [T][D]
    std::vector<uint8_t> gt_ignored;  // [G]
  };
  const ImageEval& image_eval(size_t k, size_t a, size_t i) const {
    return evals_[(k * params_.area_rngs.size() + a) * image_ids_.size() + i];
  }

  EvalParams params_;
  std::vector<int64_t> cat_ids_;    // sorted
  std::vector<int64_t> image_ids_;  // sorted
  std::vector<ImageEval> evals_;    // [K][A][I]
};

// The numbers of one summary (pycocotools' stats plus AR50), -1 where undefined.
struct CocoMetrics {
  double AP = -1, AP50 = -1, AP75 = -1, AP_small = -1, AP_medium = -1, AP_large = -1;
  double AR1 = -1, AR10 = -1, AR100 = -1, AR_small = -1, AR_medium = -1, AR_large = -1;
  double AR50 = -1;  // recall at IoU .5, maxDets 100, all areas
};

// Summary over all categories (category_index < 0) or one (index into category_ids()).
CocoMetrics summarize(const CocoEvaluator::Accumulated& acc, const EvalParams& params,
                      int category_index = -1);

// Precision at each recall threshold for IoU threshold index `t`, all areas, maxDets 100: the
// mean over the categories (all, or just `category_index`) whose entry is defined; -1 where none.
std::vector<double> precision_curve(const CocoEvaluator::Accumulated& acc, int t = 0,
                                    int category_index = -1);

// IoU of two [x, y, w, h] boxes as pycocotools' bbIou computes it (crowd: over the first box's
// area).
double box_iou(const double* dt, const double* gt, bool gt_is_crowd);

}  // namespace data
}  // namespace jfd3
