// What the two COCO targets do with a ground truth and results that were accepted: the whole
// evaluation of jfd3_eval (per-image matching, accumulation over all images and per image,
// summaries overall and per category, the PR curve), with the invariants of its output.
#pragma once

#include <cmath>
#include <vector>

#include "fuzz_common.h"
#include "jfd3/data/coco.h"
#include "jfd3/data/coco_eval.h"
#include "jfd3/error.h"

namespace jfd3_fuzz {

inline void check_metric(double v) { FUZZ_CHECK(v == -1.0 || (v >= 0.0 && v <= 1.0 + 1e-9)); }

inline void check_metrics(const jfd3::data::CocoMetrics& m) {
  for (double v : {m.AP, m.AP50, m.AP75, m.AP_small, m.AP_medium, m.AP_large, m.AR1, m.AR10,
                   m.AR100, m.AR_small, m.AR_medium, m.AR_large, m.AR50}) {
    check_metric(v);
  }
}

inline void evaluate(const jfd3::data::CocoDataset& gt,
                     const std::vector<jfd3::data::CocoAnnotation>& dt) {
  using namespace jfd3::data;
  const EvalParams params = EvalParams::coco();
  const CocoEvaluator ev(gt, dt, params);
  const CocoEvaluator::Accumulated acc = ev.accumulate_all();
  for (double p : acc.precision) check_metric(p);
  for (double r : acc.recall) check_metric(r);
  check_metrics(summarize(acc, params));
  for (int k = 0; k < acc.K && k < 8; ++k) check_metrics(summarize(acc, params, k));
  for (double p : precision_curve(acc)) check_metric(p);
  // Over a subset of the images (as the per-blur-level tables do): the first one.
  if (!gt.images.empty()) check_metrics(summarize(ev.accumulate({gt.images[0].id}), params));
}

}  // namespace jfd3_fuzz
