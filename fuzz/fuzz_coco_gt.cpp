// libFuzzer target: the COCO ground-truth reader of jfd3_eval and jfd3_blur
// (jfd3::data::read_coco_gt = read_json_file, with its NaN/Infinity token rewriting, then
// parse_coco_gt), and on success everything jfd3_eval does with a ground truth: the GT as
// results (gt_as_results, parse_coco_results), the evaluation, and the round trip through
// to_json (what jfd3_blur writes must read back).
// Input: a JSON file (real-format seeds in fuzz/corpus/coco_gt/).
#include <string>
#include <vector>

#include "coco_checks.h"
#include "fuzz_common.h"
#include "jfd3/data/coco.h"
#include "jfd3/data/json_io.h"
#include "jfd3/error.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace jfd3::data;
  const std::string path = jfd3_fuzz::write_scratch("gt.json", data, size);
  CocoDataset gt;
  try {
    gt = read_coco_gt(path);
  } catch (const jfd3::Error&) {
    return 0;
  }
  for (const CocoImage& im : gt.images) {
    // A width/height that was accepted is the one the file gives (no silent truncation).
    const nlohmann::json& r = im.record;
    if (r.contains("width") && r["width"].is_number_integer()) {
      FUZZ_CHECK(im.width == r["width"].get<int64_t>());
    }
    if (r.contains("height") && r["height"].is_number_integer()) {
      FUZZ_CHECK(im.height == r["height"].get<int64_t>());
    }
  }
  for (const CocoAnnotation& a : gt.annotations) {
    FUZZ_CHECK(gt.image_index(a.image_id) >= 0 && gt.category_index(a.category_id) >= 0);
    FUZZ_CHECK(std::isfinite(a.x) && std::isfinite(a.y) && a.w >= 0 && a.h >= 0 && a.area >= 0);
  }
  // The ground truth's own boxes as detections: accepted and evaluated.
  const std::vector<CocoAnnotation> dt = parse_coco_results(gt_as_results(gt), "gt", gt);
  jfd3_fuzz::evaluate(gt, dt);
  // What to_json writes reads back to the same records.
  const CocoDataset again = parse_coco_gt(to_json(gt), "roundtrip");
  FUZZ_CHECK(again.images.size() == gt.images.size());
  FUZZ_CHECK(again.annotations.size() == gt.annotations.size());
  FUZZ_CHECK(again.categories.size() == gt.categories.size());
  // The same document read as results (an object with an "annotations" array is accepted).
  try {
    (void)read_coco_results(path, gt);
  } catch (const jfd3::Error&) {
  }
  return 0;
}
