// libFuzzer target: the COCO results reader of jfd3_eval (jfd3::data::read_coco_results:
// read_json_file with its NaN/Infinity token rewriting, then parse_coco_results) against a fixed
// ground truth, then the whole evaluation of what was accepted.
// Input: a JSON results file (seeds in fuzz/corpus/coco_results/; the ground truth is the one of
// test/fixtures/eval/gt.json plus a crowd region and an annotation without "area").
#include <string>
#include <vector>

#include "coco_checks.h"
#include "fuzz_common.h"
#include "jfd3/data/coco.h"
#include "jfd3/error.h"

namespace {

const char kGroundTruth[] = R"({
 "images": [
  {"id": 1, "file_name": "a.png", "width": 200, "height": 160, "blur_level": "severe"},
  {"id": 2, "file_name": "b.png", "width": 200, "height": 160, "blur_level": "mild"},
  {"id": 3, "file_name": "c.png", "width": 200, "height": 160, "blur_level": "mild"},
  {"id": 4, "file_name": "d.png", "width": 200, "height": 160}
 ],
 "annotations": [
  {"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 20, 20], "area": 400, "iscrowd": 0},
  {"id": 2, "image_id": 2, "category_id": 1, "bbox": [50, 50, 10, 10], "area": 100, "iscrowd": 0},
  {"id": 3, "image_id": 2, "category_id": 2, "bbox": [100, 100, 40, 40], "area": 1600, "iscrowd": 0},
  {"id": 4, "image_id": 4, "category_id": 1, "bbox": [0, 0, 100, 100], "area": 10000, "iscrowd": 1},
  {"id": 5, "image_id": 4, "category_id": 2, "bbox": [120, 20, 60, 50]}
 ],
 "categories": [{"id": 1, "name": "drone"}, {"id": 2, "name": "bird"}]
})";

const jfd3::data::CocoDataset& ground_truth() {
  static const jfd3::data::CocoDataset* gt = new jfd3::data::CocoDataset(
      jfd3::data::parse_coco_gt(nlohmann::json::parse(kGroundTruth), "fixed ground truth"));
  return *gt;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace jfd3::data;
  const CocoDataset& gt = ground_truth();
  const std::string path = jfd3_fuzz::write_scratch("results.json", data, size);
  std::vector<CocoAnnotation> dt;
  size_t dropped = 0;
  try {
    dt = read_coco_results(path, gt, &dropped);
  } catch (const jfd3::Error&) {
    return 0;
  }
  for (const CocoAnnotation& a : dt) {
    FUZZ_CHECK(gt.image_index(a.image_id) >= 0 && gt.category_index(a.category_id) >= 0);
    FUZZ_CHECK(std::isfinite(a.score) && a.w >= 0 && a.h >= 0);
  }
  jfd3_fuzz::evaluate(gt, dt);
  return 0;
}
