// jfd3_eval's reports: COCO metrics overall, per class and per value of image attributes, as a
// table and as JSON; and the signal-to-clutter report.
//
// JSON of a detection report:
//   {"all": METRICS, "per_class": {name: METRICS}, "pr_curve_iou50": {...},
//    "by": {attribute: {value: {"all": METRICS, "per_class": {...}}}}}
// METRICS = {"AP", "AP50", "AP75", "AP_small", "AP_medium", "AP_large", "AR1", "AR10", "AR100",
//            "AR50", "AR_small", "AR_medium", "AR_large", "images", "gt", "dt"}, -1 = undefined.
#pragma once

#include <iosfwd>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "jfd3/data/coco.h"
#include "jfd3/data/coco_eval.h"
#include "jfd3/data/pr_plot.h"

namespace jfd3 {
namespace data {

struct EvalGroup {
  std::string label;                  // "all" or the attribute value
  size_t images = 0, gt = 0, dt = 0;  // gt: non-crowd boxes; dt: detections of GT categories
  CocoMetrics all;
  std::vector<CocoMetrics> per_class;  // by category index (categories sorted by id)
  std::vector<double> pr50;            // precision at the 101 recall thresholds, IoU .5
};

struct EvalReport {
  std::vector<CocoCategory> categories;  // sorted by id
  EvalGroup overall;
  // attribute -> one group per value; images without the attribute are counted in `missing`.
  struct Breakdown {
    std::string attribute;
    std::vector<EvalGroup> groups;
    size_t missing = 0;
  };
  std::vector<Breakdown> by;
  std::vector<double> recall_thresholds;
};

// The text of an attribute value as a breakdown key: strings as they are, other JSON as dumped.
std::string attribute_key(const nlohmann::json& value);

// Evaluates `dt` against `gt`, overall and for each attribute in `by`. Throws jfd3::Error when
// no image of `gt` has one of the attributes.
EvalReport evaluate_report(const CocoDataset& gt, const std::vector<CocoAnnotation>& dt,
                           const std::vector<std::string>& by);

nlohmann::json to_json(const CocoMetrics& m);
nlohmann::json to_json(const EvalReport& report);
// The table: paper columns first (AP50, AR50, AP, AR = AR@100), then the rest of COCO's.
void print_report(std::ostream& out, const EvalReport& report);
// PR curves at IoU .5: one per value of the first breakdown (plus "all"), or "all" and one per
// class when there is no breakdown.
std::vector<PrCurve> report_curves(const EvalReport& report);

struct ScrOptions {
  std::string image_root;        // file_name / sharp_file are relative to it
  std::string feature_root;      // if set: <feature_root>/<file_name without extension>.npy maps
  double margin = 20.0;          // background ring width, in image pixels
  std::vector<std::string> by;   // default: blur_level when the images have it
  int64_t progress_every = 500;  // images between progress lines on stderr; <= 0: none
};

// Mean SCR of the non-crowd GT boxes of the blurred images (file_name), of their sharp
// counterparts (sharp_file, when present) and of the feature maps, overall and per attribute
// value. Boxes whose SCR is undefined (flat ring, box outside the image) are counted, not averaged.
nlohmann::json scr_report(const CocoDataset& gt, const ScrOptions& options);
void print_scr_report(std::ostream& out, const nlohmann::json& report);

}  // namespace data
}  // namespace jfd3
