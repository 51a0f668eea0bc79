// COCO evaluation against hand-computed values. Each case spells out the TP/FP sequence, the
// recall and precision it gives and the 101-point average, the way pycocotools computes it.
#include <gtest/gtest.h>

#include <cfloat>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <string>

#include <unistd.h>

#include "jfd3/data/coco.h"
#include "jfd3/data/coco_eval.h"
#include "jfd3/data/eval_report.h"
#include "jfd3/error.h"

namespace {

using jfd3::data::CocoAnnotation;
using jfd3::data::CocoDataset;
using jfd3::data::CocoEvaluator;
using jfd3::data::CocoMetrics;
using nlohmann::json;

// A GT annotation record.
json box(int64_t image, int64_t cat, double x, double y, double w, double h, int crowd = 0) {
  return {{"image_id", image},
          {"category_id", cat},
          {"bbox", {x, y, w, h}},
          {"area", w * h},
          {"iscrowd", crowd}};
}
// A detection record.
json det(int64_t image, int64_t cat, double x, double y, double w, double h, double score) {
  return {{"image_id", image}, {"category_id", cat}, {"bbox", {x, y, w, h}}, {"score", score}};
}

// Lists are std::vector<json>: a braced list of one json value would be a copy, not an array.
CocoDataset make_gt(int n_images, std::vector<json> annotations, int n_categories = 1,
                    std::vector<json> image_attrs = {}) {
  json images = json::array();
  for (int i = 1; i <= n_images; ++i) {
    json im = {{"id", i},
               {"file_name", "img" + std::to_string(i) + ".png"},
               {"width", 640},
               {"height", 512}};
    if (image_attrs.size() >= static_cast<size_t>(i)) im.update(image_attrs[i - 1]);
    images.push_back(im);
  }
  json cats = json::array();
  for (int c = 1; c <= n_categories; ++c)
    cats.push_back({{"id", c}, {"name", "c" + std::to_string(c)}});
  for (size_t i = 0; i < annotations.size(); ++i) annotations[i]["id"] = i + 1;
  return jfd3::data::parse_coco_gt(
      {{"images", images}, {"annotations", json(annotations)}, {"categories", cats}}, "gt.json");
}

CocoMetrics evaluate(const CocoDataset& gt, const std::vector<json>& dets, int category = -1) {
  const std::vector<CocoAnnotation> dt = jfd3::data::parse_coco_results(json(dets), "dt.json", gt);
  const CocoEvaluator ev(gt, dt);
  return jfd3::data::summarize(ev.accumulate_all(), ev.params(), category);
}

// The 101-point value of a sequence whose interpolated precision is `p_lo` at recall thresholds
// 0 .. 0.50 (51 points) and `p_hi` at 0.51 .. 1.00 (50 points).
double two_step(double p_lo, double p_hi) { return (51 * p_lo + 50 * p_hi) / 101; }

constexpr double kTol = 1e-12;

TEST(CocoEval, ThresholdsAreNumpyLinspaceBitForBit) {
  const jfd3::data::EvalParams p = jfd3::data::EvalParams::coco();
  ASSERT_EQ(p.iou_thrs.size(), 10u);
  ASSERT_EQ(p.rec_thrs.size(), 101u);
  // Values printed by numpy 1.24: np.linspace(.5, .95, 10), np.linspace(0, 1, 101).
  EXPECT_EQ(p.iou_thrs[5], 0.75);
  EXPECT_EQ(p.iou_thrs[8], 0.8999999999999999);
  EXPECT_EQ(p.iou_thrs[9], 0.95);
  EXPECT_EQ(p.rec_thrs[50], 0.5);
  EXPECT_EQ(p.rec_thrs[57], 0.5700000000000001);
  EXPECT_EQ(p.rec_thrs[100], 1.0);
}

TEST(CocoEval, BoxIouMatchesMaskApi) {
  const double a[4] = {0, 0, 10, 10}, b[4] = {5, 0, 10, 10}, c[4] = {20, 20, 5, 5};
  EXPECT_DOUBLE_EQ(jfd3::data::box_iou(a, b, false), 50.0 / 150.0);
  EXPECT_DOUBLE_EQ(jfd3::data::box_iou(a, b, true), 50.0 / 100.0);  // over the first box's area
  EXPECT_EQ(jfd3::data::box_iou(a, c, false), 0.0);
}

TEST(CocoEval, PerfectDetectionsGiveOne) {
  const CocoDataset gt = make_gt(
      2, {box(1, 1, 10, 10, 20, 20), box(1, 1, 100, 100, 50, 40), box(2, 1, 300, 200, 120, 110)});
  const CocoMetrics m = evaluate(gt, jfd3::data::gt_as_results(gt).get<std::vector<json>>());
  // Precision is TP / (TP + FP + eps): 1 - 2.2e-16 after the first TP, exactly 1 from the
  // second on (2 + eps rounds to 2), and the interpolation takes the maximum to the right.
  EXPECT_DOUBLE_EQ(m.AP, 1.0);
  EXPECT_DOUBLE_EQ(m.AP50, 1.0);
  EXPECT_DOUBLE_EQ(m.AP75, 1.0);
  EXPECT_DOUBLE_EQ(m.AR100, 1.0);
  EXPECT_DOUBLE_EQ(m.AR50, 1.0);
  EXPECT_DOUBLE_EQ(m.AR1, 2.0 / 3.0);  // image 1 keeps one of its two boxes at maxDets 1
  EXPECT_DOUBLE_EQ(m.AP_small, 1.0);   // 20x20
  EXPECT_DOUBLE_EQ(m.AP_medium, 1.0);  // 50x40
  EXPECT_DOUBLE_EQ(m.AP_large, 1.0);   // 120x110
}

TEST(CocoEval, AllMissesGiveZero) {
  const CocoDataset gt = make_gt(1, {box(1, 1, 10, 10, 20, 20)});
  const CocoMetrics m =
      evaluate(gt, {det(1, 1, 200, 200, 20, 20, 0.9), det(1, 1, 0, 0, 5, 5, 0.8)});
  EXPECT_EQ(m.AP, 0.0);
  EXPECT_EQ(m.AP50, 0.0);
  EXPECT_EQ(m.AR100, 0.0);
  EXPECT_EQ(m.AR50, 0.0);
}

TEST(CocoEval, NoDetectionsGiveZeroNotUndefined) {
  const CocoDataset gt = make_gt(2, {box(1, 1, 10, 10, 20, 20)});
  const CocoMetrics m = evaluate(gt, {});
  EXPECT_EQ(m.AP, 0.0);
  EXPECT_EQ(m.AR100, 0.0);
  EXPECT_EQ(m.AP_large, -1.0);  // no large GT: undefined
}

TEST(CocoEval, NoGroundTruthIsUndefined) {
  const CocoDataset gt = make_gt(1, {});
  const CocoMetrics m = evaluate(gt, {det(1, 1, 0, 0, 10, 10, 0.9)});
  EXPECT_EQ(m.AP, -1.0);
  EXPECT_EQ(m.AR100, -1.0);
}

TEST(CocoEval, DuplicateIsAFalsePositive) {
  // GT A and B; detections A (.9), A again (.8), B (.7): TP, FP, TP.
  // tp 1,1,2  fp 0,1,1  recall .5,.5,1  precision 1,.5,.667 -> interpolated 1,.667,.667.
  // Recall thresholds 0 .. .50 read position 0 (the first recall >= t): 1; .51 .. 1: 2/3.
  const CocoDataset gt = make_gt(1, {box(1, 1, 0, 0, 10, 10), box(1, 1, 50, 50, 10, 10)});
  const CocoMetrics m = evaluate(gt, {det(1, 1, 0, 0, 10, 10, 0.9), det(1, 1, 0, 0, 10, 10, 0.8),
                                      det(1, 1, 50, 50, 10, 10, 0.7)});
  EXPECT_NEAR(m.AP, two_step(1, 2.0 / 3), kTol);
  EXPECT_NEAR(m.AP, 253.0 / 303.0, kTol);
  EXPECT_DOUBLE_EQ(m.AR100, 1.0);
}

TEST(CocoEval, ScoreOrderChangesAp) {
  const CocoDataset gt = make_gt(1, {box(1, 1, 0, 0, 10, 10), box(1, 1, 50, 50, 10, 10)});
  auto with_fp_score = [&](double fp_score) {
    return evaluate(gt, {det(1, 1, 0, 0, 10, 10, 0.8), det(1, 1, 50, 50, 10, 10, 0.6),
                         det(1, 1, 200, 200, 10, 10, fp_score)});
  };
  // FP last: TP, TP, FP -> precision 1 up to recall 1.
  EXPECT_DOUBLE_EQ(with_fp_score(0.1).AP, 1.0);
  // FP in the middle: TP, FP, TP -> 253/303 (see DuplicateIsAFalsePositive).
  EXPECT_NEAR(with_fp_score(0.7).AP, 253.0 / 303.0, kTol);
  // FP first: FP, TP, TP -> recall 0,.5,1, precision 0,.5,.667 -> interpolated .667 everywhere.
  EXPECT_NEAR(with_fp_score(0.9).AP, 2.0 / 3.0, kTol);
  EXPECT_DOUBLE_EQ(with_fp_score(0.9).AR100, 1.0);  // recall does not depend on the order
}

TEST(CocoEval, EqualScoresKeepInputOrder) {
  // One GT; a miss and a hit with the same score. The stable sort keeps the file order.
  const CocoDataset gt = make_gt(1, {box(1, 1, 0, 0, 10, 10)});
  const json miss = det(1, 1, 100, 100, 10, 10, 0.5), hit = det(1, 1, 0, 0, 10, 10, 0.5);
  // miss first: FP, TP -> recall 0, 1; precision 0, .5 -> .5 at every threshold.
  EXPECT_NEAR(evaluate(gt, {miss, hit}).AP, 0.5, kTol);
  EXPECT_DOUBLE_EQ(evaluate(gt, {hit, miss}).AP, 1.0);
}

TEST(CocoEval, PartialOverlapCountsUpToItsIou) {
  // IoU = 72 / 100 = .72: a TP at thresholds .50 .55 .60 .65 .70, a miss at .75 .. .95.
  const CocoDataset gt = make_gt(1, {box(1, 1, 0, 0, 10, 10)});
  const CocoMetrics m = evaluate(gt, {det(1, 1, 0, 0, 10, 7.2, 0.9)});
  EXPECT_NEAR(m.AP, 0.5, kTol);
  EXPECT_DOUBLE_EQ(m.AP50, 1.0);
  EXPECT_EQ(m.AP75, 0.0);
  EXPECT_NEAR(m.AR100, 0.5, kTol);
  EXPECT_DOUBLE_EQ(m.AR50, 1.0);
}

TEST(CocoEval, IouTieGoesToTheLaterGroundTruth) {
  // GT A [0,0,10,10], B [4,0,10,10]; D [2,0,10,10] (.9) overlaps both with IoU 80/120 = 2/3,
  // D2 = A (.8). pycocotools lets the later GT win a tie, so D takes B and D2 takes A.
  // t <= .65 (4 thresholds): TP, TP -> 1.
  // t >= .70 (6): D misses: FP, TP -> recall 0, .5; precision 0, .5 -> .5 up to recall .5, then
  // 0: (51 * .5) / 101.
  const CocoDataset gt = make_gt(1, {box(1, 1, 0, 0, 10, 10), box(1, 1, 4, 0, 10, 10)});
  const CocoMetrics m = evaluate(gt, {det(1, 1, 2, 0, 10, 10, 0.9), det(1, 1, 0, 0, 10, 10, 0.8)});
  EXPECT_NEAR(m.AP, (4 * 1.0 + 6 * two_step(0.5, 0)) / 10, kTol);
}

TEST(CocoEval, CrowdRegionsAreIgnoredAndMatchMany) {
  // Crowd GT [0,0,100,100] and a regular GT R [200,200,10,10]. Detections:
  //   c1 [10,10,20,20] .95: inside the crowd region, IoU (over c1's area) 1 -> ignored;
  //   c2 [90,0,20,10] .92: 100 of its 200 px in the crowd region: IoU .5;
  //   r  [200,200,10,10] .90: TP.
  // t = .50: c2 also matches the crowd (a crowd GT takes any number): ignored -> TP only: 1.
  // t >= .55: c2 is an FP before r: recall 0, 1; precision 0, .5 -> .5 everywhere.
  const CocoDataset gt = make_gt(1, {box(1, 1, 0, 0, 100, 100, 1), box(1, 1, 200, 200, 10, 10)});
  const CocoMetrics m =
      evaluate(gt, {det(1, 1, 10, 10, 20, 20, 0.95), det(1, 1, 90, 0, 20, 10, 0.92),
                    det(1, 1, 200, 200, 10, 10, 0.90)});
  EXPECT_NEAR(m.AP, (1.0 + 9 * 0.5) / 10, kTol);
  EXPECT_DOUBLE_EQ(m.AP50, 1.0);
  EXPECT_NEAR(m.AP75, 0.5, kTol);
  EXPECT_DOUBLE_EQ(m.AR100, 1.0);  // the crowd GT is not counted

  // Only a crowd region: nothing to find, undefined; the detections in it are not FPs.
  const CocoDataset crowd_only = make_gt(1, {box(1, 1, 0, 0, 100, 100, 1)});
  EXPECT_EQ(evaluate(crowd_only, {det(1, 1, 10, 10, 20, 20, 0.9)}).AP, -1.0);
}

TEST(CocoEval, EmptyImagesContributeOnlyTheirFalsePositives) {
  const CocoDataset gt = make_gt(3, {box(1, 1, 0, 0, 10, 10)});
  // Images 2 and 3 have no GT. A low-scored FP there changes nothing.
  EXPECT_DOUBLE_EQ(evaluate(gt, {det(1, 1, 0, 0, 10, 10, 0.9), det(2, 1, 0, 0, 10, 10, 0.1)}).AP,
                   1.0);
  // A high-scored one comes first: FP, TP -> .5.
  EXPECT_NEAR(evaluate(gt, {det(1, 1, 0, 0, 10, 10, 0.9), det(3, 1, 0, 0, 10, 10, 0.95)}).AP, 0.5,
              kTol);
  // Images without GT or detections change nothing.
  EXPECT_DOUBLE_EQ(evaluate(gt, {det(1, 1, 0, 0, 10, 10, 0.9)}).AP, 1.0);
}

TEST(CocoEval, MaxDetsCutOff) {
  // 100 higher-scored misses push the hit to rank 101 of its image: cut at maxDets 100.
  const CocoDataset gt = make_gt(1, {box(1, 1, 0, 0, 10, 10)});
  std::vector<json> dets;
  for (int i = 0; i < 100; ++i)
    dets.push_back(det(1, 1, 100 + 11 * i, 300, 10, 10, 0.99 - i * 1e-3));
  dets.push_back(det(1, 1, 0, 0, 10, 10, 0.5));
  const CocoMetrics cut = evaluate(gt, dets);
  EXPECT_EQ(cut.AP, 0.0);
  EXPECT_EQ(cut.AR100, 0.0);
  dets.erase(dets.begin());  // 99 misses: the hit is rank 100, kept; FP x99 then TP
  const CocoMetrics kept = evaluate(gt, dets);
  EXPECT_NEAR(kept.AP, 1.0 / (100 + DBL_EPSILON), kTol);
  EXPECT_DOUBLE_EQ(kept.AR100, 1.0);
  EXPECT_EQ(kept.AR10, 0.0);

  // Three boxes in one image, all found: AR@1 = 1/3, AR@10 = 1.
  const CocoDataset three =
      make_gt(1, {box(1, 1, 0, 0, 10, 10), box(1, 1, 50, 0, 10, 10), box(1, 1, 100, 0, 10, 10)});
  const CocoMetrics m = evaluate(three, jfd3::data::gt_as_results(three).get<std::vector<json>>());
  EXPECT_NEAR(m.AR1, 1.0 / 3.0, kTol);
  EXPECT_DOUBLE_EQ(m.AR10, 1.0);

  // maxDets counts per image and category: one box of each of two classes, AR@1 = 1.
  const CocoDataset two = make_gt(1, {box(1, 1, 0, 0, 10, 10), box(1, 2, 50, 0, 10, 10)}, 2);
  EXPECT_DOUBLE_EQ(evaluate(two, jfd3::data::gt_as_results(two).get<std::vector<json>>()).AR1, 1.0);
}

TEST(CocoEval, SmallMediumLarge) {
  // GT s 10x10 (100, small), m 40x50 (2000, medium), l 100x100 (10000, large).
  // Detections: s exact (.9), a miss of area 2000 (.8), l exact (.7).
  const CocoDataset gt =
      make_gt(1, {box(1, 1, 0, 0, 10, 10), box(1, 1, 100, 0, 40, 50), box(1, 1, 300, 0, 100, 100)});
  const CocoMetrics m =
      evaluate(gt, {det(1, 1, 0, 0, 10, 10, 0.9), det(1, 1, 100, 300, 40, 50, 0.8),
                    det(1, 1, 300, 0, 100, 100, 0.7)});
  // all: TP, FP, TP of 3 GT -> recall 1/3 1/3 2/3, precision 1 .5 .667 -> interpolated
  // 1 .667 .667: 1 at thresholds 0 .. .33 (34), 2/3 at .34 .. .66 (33), 0 above 2/3.
  EXPECT_NEAR(m.AP, (34 + 33 * 2.0 / 3.0) / 101, kTol);
  EXPECT_NEAR(m.AR100, 2.0 / 3.0, kTol);
  // small: s is the only GT; the miss (area 2000) is outside the range -> ignored; l matches an
  // ignored GT -> ignored. One TP: 1.
  EXPECT_DOUBLE_EQ(m.AP_small, 1.0);
  // medium: m is not found; the miss (area 2000) is an FP: 0.
  EXPECT_EQ(m.AP_medium, 0.0);
  EXPECT_EQ(m.AR_medium, 0.0);
  EXPECT_DOUBLE_EQ(m.AP_large, 1.0);
  EXPECT_DOUBLE_EQ(m.AR_large, 1.0);

  // 32x32 = 1024 lies in both small [0, 1024] and medium [1024, 9216] (ranges are inclusive).
  const CocoDataset edge = make_gt(1, {box(1, 1, 0, 0, 32, 32)});
  const CocoMetrics e = evaluate(edge, jfd3::data::gt_as_results(edge).get<std::vector<json>>());
  EXPECT_DOUBLE_EQ(e.AP_small, 1.0);
  EXPECT_DOUBLE_EQ(e.AP_medium, 1.0);
  EXPECT_EQ(e.AP_large, -1.0);

  // The range uses the GT's "area" field, not w*h: a 10x10 box recorded with area 2000 is medium.
  json a = box(1, 1, 0, 0, 10, 10);
  a["area"] = 2000;
  const CocoDataset by_field = make_gt(1, {a});
  const CocoMetrics f =
      evaluate(by_field, jfd3::data::gt_as_results(by_field).get<std::vector<json>>());
  EXPECT_DOUBLE_EQ(f.AP_medium, 1.0);
  EXPECT_EQ(f.AP_small, -1.0);  // the detection matched an ignored GT: ignored, no GT left
}

TEST(CocoEval, AllClassesIsTheMeanOverClassesWithGroundTruth) {
  // Class 1: perfect (1). Class 2: TP, FP, TP (253/303). Class 3: a detection, no GT (-1).
  const CocoDataset gt = make_gt(
      1, {box(1, 1, 0, 0, 10, 10), box(1, 2, 100, 0, 10, 10), box(1, 2, 200, 0, 10, 10)}, 3);
  const std::vector<json> dets = {det(1, 1, 0, 0, 10, 10, 0.9), det(1, 2, 100, 0, 10, 10, 0.9),
                                  det(1, 2, 100, 0, 10, 10, 0.8), det(1, 2, 200, 0, 10, 10, 0.7),
                                  det(1, 3, 0, 0, 10, 10, 0.9)};
  EXPECT_DOUBLE_EQ(evaluate(gt, dets, 0).AP, 1.0);
  EXPECT_NEAR(evaluate(gt, dets, 1).AP, 253.0 / 303.0, kTol);
  EXPECT_EQ(evaluate(gt, dets, 2).AP, -1.0);
  EXPECT_NEAR(evaluate(gt, dets).AP, (1.0 + 253.0 / 303.0) / 2, kTol);
}

TEST(CocoEval, BreakdownByImageAttribute) {
  // Image 1 (mild) found, image 2 (severe) missed, image 3 (no attribute) found.
  const CocoDataset gt =
      make_gt(3, {box(1, 1, 0, 0, 10, 10), box(2, 1, 0, 0, 10, 10), box(3, 1, 0, 0, 10, 10)}, 1,
              {{{"blur_level", "mild"}}, {{"blur_level", "severe"}}, json::object()});
  const std::vector<CocoAnnotation> dt = jfd3::data::parse_coco_results(
      json::array({det(1, 1, 0, 0, 10, 10, 0.9), det(3, 1, 0, 0, 10, 10, 0.8)}), "dt.json", gt);
  const jfd3::data::EvalReport r = jfd3::data::evaluate_report(gt, dt, {"blur_level"});
  ASSERT_EQ(r.by.size(), 1u);
  const auto& b = r.by[0];
  EXPECT_EQ(b.missing, 1u);
  ASSERT_EQ(b.groups.size(), 2u);
  EXPECT_EQ(b.groups[0].label, "severe");  // severity order, not alphabetical
  EXPECT_EQ(b.groups[0].all.AP, 0.0);
  EXPECT_EQ(b.groups[1].label, "mild");
  EXPECT_DOUBLE_EQ(b.groups[1].all.AP, 1.0);
  EXPECT_EQ(b.groups[1].images, 1u);
  // Overall: TP, TP of 3 GT -> precision 1 up to recall 2/3, then 0: 67 of 101 points.
  EXPECT_NEAR(r.overall.all.AP, 67.0 / 101.0, kTol);

  const json j = jfd3::data::to_json(r);
  for (const char* key : {"AP", "AP50", "AP75", "AR1", "AR100", "AR50"}) {
    EXPECT_TRUE(j["all"].contains(key)) << key;
    EXPECT_TRUE(j["per_class"]["c1"].contains(key)) << key;
    EXPECT_TRUE(j["by"]["blur_level"]["mild"]["all"].contains(key)) << key;
    EXPECT_TRUE(j["by"]["blur_level"]["severe"]["per_class"]["c1"].contains(key)) << key;
  }
  EXPECT_THROW(jfd3::data::evaluate_report(gt, dt, {"no_such_attribute"}), jfd3::Error);
}

// --- bad input
// ------------------------------------------------------------------------------------

class BadInput : public ::testing::Test {
 protected:
  std::string write(const std::string& name, const std::string& text) {
    const std::string path =
        ::testing::TempDir() + "jfd3_eval_" + std::to_string(::getpid()) + "_" + name;
    std::ofstream(path) << text;
    paths_.push_back(path);
    return path;
  }
  void TearDown() override {
    for (const std::string& p : paths_) std::remove(p.c_str());
  }
  // The message of the jfd3::Error that `f` throws.
  template <typename F>
  std::string message_of(F f) {
    try {
      f();
    } catch (const jfd3::Error& e) {
      return e.what();
    }
    return "(no error)";
  }
  std::vector<std::string> paths_;
  const std::string gt_text_ =
      R"({"images": [{"id": 1}, {"id": 2}], "categories": [{"id": 1, "name": "drone"}],
          "annotations": [{"id": 7, "image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 10]}]})";
};

TEST_F(BadInput, MalformedJsonNamesFileAndPosition) {
  const std::string p = write("bad.json", "{\"images\": [\n  {\"id\": 1,,}\n]}");
  const std::string m = message_of([&] { jfd3::data::read_coco_gt(p); });
  EXPECT_NE(m.find(p + ": malformed JSON"), std::string::npos) << m;
  EXPECT_NE(m.find("line 2"), std::string::npos) << m;
}

TEST_F(BadInput, MissingFile) {
  const std::string m = message_of([&] { jfd3::data::read_coco_gt("/nonexistent/gt.json"); });
  EXPECT_NE(m.find("/nonexistent/gt.json: cannot open"), std::string::npos) << m;
}

TEST_F(BadInput, NanWidthNamesTheRecord) {
  const CocoDataset gt = jfd3::data::read_coco_gt(write("gt.json", gt_text_));
  // Python's json.dump writes NaN as a bare token.
  const std::string dt =
      write("dt.json", R"([{"image_id": 1, "category_id": 1, "bbox": [0, 0, 5, 5], "score": 0.5},
                     {"image_id": 2, "category_id": 1, "bbox": [0, 0, NaN, 5], "score": 0.5}])");
  EXPECT_EQ(message_of([&] { jfd3::data::read_coco_results(dt, gt); }),
            dt + ": record 1 (image_id 2): bbox width is NaN");
}

TEST_F(BadInput, NegativeSizeUnknownImageAndMissingScore) {
  const CocoDataset gt = jfd3::data::read_coco_gt(write("gt.json", gt_text_));
  const std::string neg = write(
      "neg.json", R"([{"image_id": 1, "category_id": 1, "bbox": [0, 0, 5, -2], "score": 1}])");
  EXPECT_EQ(message_of([&] { jfd3::data::read_coco_results(neg, gt); }),
            neg + ": record 0 (image_id 1): bbox height is negative (-2)");
  const std::string unknown = write(
      "unknown.json", R"([{"image_id": 123, "category_id": 1, "bbox": [0, 0, 5, 5], "score": 1}])");
  EXPECT_NE(message_of([&] {
              jfd3::data::read_coco_results(unknown, gt);
            }).find(": record 0 (image_id 123): image_id 123 is not an image of"),
            std::string::npos);
  const std::string no_score =
      write("noscore.json", R"([{"image_id": 1, "category_id": 1, "bbox": [0, 0, 5, 5]}])");
  EXPECT_EQ(message_of([&] { jfd3::data::read_coco_results(no_score, gt); }),
            no_score + ": record 0 (image_id 1): score is missing (null)");
  const std::string infinite =
      write("inf.json",
            R"([{"image_id": 1, "category_id": 1, "bbox": [0, 0, 5, 5], "score": Infinity}])");
  EXPECT_EQ(message_of([&] { jfd3::data::read_coco_results(infinite, gt); }),
            infinite + ": record 0 (image_id 1): score is infinite");
}

TEST_F(BadInput, GroundTruthRecords) {
  const std::string bad_image =
      write("gt_img.json", R"({"images": [{"id": 1}], "categories": [{"id": 1}],
                         "annotations": [{"id": 5, "image_id": 9, "category_id": 1,
                                          "bbox": [0, 0, 1, 1]}]})");
  EXPECT_EQ(message_of([&] { jfd3::data::read_coco_gt(bad_image); }),
            bad_image + ": annotations record 0 (id 5): image_id 9 is not in \"images\"");
  const std::string bad_box =
      write("gt_box.json", R"({"images": [{"id": 1}], "categories": [{"id": 1}],
                         "annotations": [{"id": 5, "image_id": 1, "category_id": 1,
                                          "bbox": [0, 0, 1]}]})");
  EXPECT_EQ(message_of([&] { jfd3::data::read_coco_gt(bad_box); }),
            bad_box + ": annotations record 0 (id 5): bbox must be [x, y, w, h] (found [0,0,1])");
  const std::string dup =
      write("gt_dup.json", R"({"images": [{"id": 1}, {"id": 1}], "categories": []})");
  EXPECT_EQ(message_of([&] { jfd3::data::read_coco_gt(dup); }),
            dup + ": images record 1 (id 1): duplicate image id");
  const std::string not_coco = write("gt_list.json", "[1, 2]");
  EXPECT_NE(message_of([&] { jfd3::data::read_coco_gt(not_coco); }).find("expected a COCO object"),
            std::string::npos);
}

TEST_F(BadInput, UnknownCategoryIsDroppedLikePycocotools) {
  const CocoDataset gt = jfd3::data::read_coco_gt(write("gt.json", gt_text_));
  size_t dropped = 0;
  const auto dt = jfd3::data::parse_coco_results(
      json::array({det(1, 1, 0, 0, 10, 10, 0.9), det(1, 5, 0, 0, 10, 10, 0.9)}), "dt.json", gt,
      &dropped);
  EXPECT_EQ(dt.size(), 1u);
  EXPECT_EQ(dropped, 1u);
}

}  // namespace
