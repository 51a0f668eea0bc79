// DfineDecoder and postprocess parity with the PyTorch reference (jfd3_spec.md §2.6, §2.7, §6).
// The decoder is fed the golden enc.P4 / enc.P5 and every traced tensor must match within 1e-4 of
// its scale at both golden sizes; the selected query indices must match exactly. postprocess is
// fed the golden dec.logits / dec.boxes and must give the golden detections as a set (score within
// 1e-4, box within 1e-3 px).
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "alloc_counter.h"
#include "jfd3/error.h"
#include "jfd3/modules/dfine_decoder.h"
#include "parity.h"

namespace {

using namespace jfd3;
using jfd3::testing::golden;
using jfd3::testing::near_golden;
using jfd3::testing::reference_weights;

using jfd3::testing::relative_error;

DfineDecoder load_decoder() {
  DfineDecoder dec;
  dec.load(Weights(reference_weights(), "decoder."), Act::kSiLU);
  return dec;
}

class DecoderParity : public ::testing::TestWithParam<const char*> {};

TEST_P(DecoderParity, MatchesGoldenTensors) {
  const std::string size = GetParam();
  DfineDecoder dec = load_decoder();
  ASSERT_EQ(dec.num_classes(), 1);
  const Tensor p4 = golden(size, "enc.P4"), p5 = golden(size, "enc.P5");
  dec.prepare(p4.dim(1), p4.dim(2), p5.dim(1), p5.dim(2));
  const Tensor golden_idx = golden(size, "dec.topk_idx");
  ASSERT_EQ(dec.num_queries(), golden_idx.numel());
  ThreadPool pool(2);
  Trace trace;
  Tensor logits, boxes;
  dec.forward(p4, p5, logits, boxes, pool, &trace);

  // The query selection must pick the same tokens in the same order: every later tensor is
  // indexed by query.
  const Tensor& idx = trace.at("dec.topk_idx");
  ASSERT_EQ(idx.shape(), golden_idx.shape());
  int64_t mismatched = 0;
  for (int64_t q = 0; q < idx.numel(); ++q) mismatched += idx[q] != golden_idx[q];
  EXPECT_EQ(mismatched, 0) << size << ": top-k order differs from the reference";

  std::vector<std::string> names = {"dec.memory", "dec.enc_output", "dec.enc_logits",
                                    "dec.ref0",   "dec.content",    "dec.r_init"};
  for (int i = 0; i < 3; ++i) {
    for (const char* part : {".t", ".corners", ".box"}) {
      names.push_back("dec.layer" + std::to_string(i) + part);
    }
  }
  names.push_back("dec.logits");
  names.push_back("dec.boxes");
  for (const std::string& name : names) {
    ASSERT_TRUE(trace.count(name)) << name;
    const Tensor expected = golden(size, name);
    const Tensor& actual = trace.at(name);
    EXPECT_TRUE(near_golden(expected, actual)) << size << " " << name;
    std::printf("[parity] %s %-20s max rel err %.3g\n", size.c_str(), name.c_str(),
                relative_error(expected, actual));
  }
  EXPECT_TRUE(near_golden(golden(size, "dec.logits"), logits));
  EXPECT_TRUE(near_golden(golden(size, "dec.boxes"), boxes));

  // Again, untraced, on one thread: identical up to rounding.
  ThreadPool single(1);
  Tensor logits1, boxes1;
  dec.forward(p4, p5, logits1, boxes1, single);
  EXPECT_TRUE(near_golden(logits, logits1, 1e-5));
  EXPECT_TRUE(near_golden(boxes, boxes1, 1e-5));
}

TEST_P(DecoderParity, PostprocessMatchesGoldenAsSet) {
  const std::string size = GetParam();
  const Tensor logits = golden(size, "dec.logits"), boxes = golden(size, "dec.boxes");
  const Tensor input = golden(size, "input");  // [3, H, W]
  const float image_w = float(input.dim(2)), image_h = float(input.dim(1));
  const Tensor scores = golden(size, "post.scores"), labels = golden(size, "post.labels");
  const Tensor gboxes = golden(size, "post.boxes");
  const int64_t k = scores.numel();
  std::vector<RawDetection> out;
  Trace trace;
  postprocess(logits, boxes, image_w, image_h, k, out, &trace);
  ASSERT_EQ(int64_t(out.size()), k);
  // Scores descend.
  for (int64_t j = 1; j < k; ++j) EXPECT_GE(out[j - 1].score, out[j].score) << j;
  // As sets: each golden detection has an unused match (same label, score ±1e-4, box ±1e-3 px).
  std::vector<bool> used(k, false);
  double worst_score = 0.0, worst_box = 0.0;
  for (int64_t g = 0; g < k; ++g) {
    int64_t match = -1;
    for (int64_t j = 0; j < k && match < 0; ++j) {
      if (used[j] || out[j].class_id != int(labels[g])) continue;
      const double ds = std::fabs(out[j].score - scores[g]);
      const float b[4] = {out[j].x1, out[j].y1, out[j].x2, out[j].y2};
      double db = 0.0;
      for (int e = 0; e < 4; ++e) db = std::max(db, std::fabs(double(b[e]) - gboxes[g * 4 + e]));
      if (ds <= 1e-4 && db <= 1e-3) {
        match = j;
        worst_score = std::max(worst_score, ds);
        worst_box = std::max(worst_box, db);
      }
    }
    ASSERT_GE(match, 0) << size << ": golden detection " << g << " (score " << scores[g]
                        << ") has no match";
    used[match] = true;
  }
  std::printf(
      "[parity] %s post (as a set of %lld): max |score diff| %.3g, max |box diff| %.3g px\n",
      size.c_str(), static_cast<long long>(k), worst_score, worst_box);
  // The traced tensors are the same detections in rank order.
  EXPECT_EQ(trace.at("post.scores").shape(), scores.shape());
  EXPECT_EQ(trace.at("post.boxes").shape(), gboxes.shape());
  EXPECT_EQ(trace.at("post.labels").shape(), labels.shape());
}

INSTANTIATE_TEST_SUITE_P(Sizes, DecoderParity, ::testing::Values("128x160", "512x640"));

TEST(Postprocess, RanksFlatScoresAndDecodesBoxes) {
  // Q = 3, C = 2: flat scores σ(l) ranked over all 6; ties by the lower flat index.
  const Tensor logits(Shape{3, 2}, {0.0f, 2.0f, -1.0f, 2.0f, 5.0f, -3.0f});
  const Tensor boxes(Shape{3, 4}, {0.5f, 0.5f, 0.2f, 0.4f,    //
                                   0.25f, 0.75f, 0.5f, 0.5f,  //
                                   0.1f, 0.2f, 0.1f, 0.2f});
  std::vector<RawDetection> out;
  postprocess(logits, boxes, 100.0f, 50.0f, 4, out);
  ASSERT_EQ(out.size(), 4u);
  EXPECT_EQ(out[0].class_id, 0);  // flat 4: query 2, class 0
  EXPECT_NEAR(out[0].score, 1.0f / (1.0f + std::exp(-5.0f)), 1e-6f);
  EXPECT_NEAR(out[0].x1, 5.0f, 1e-4f);
  EXPECT_NEAR(out[0].y1, 5.0f, 1e-4f);
  EXPECT_NEAR(out[0].x2, 15.0f, 1e-4f);
  EXPECT_NEAR(out[0].y2, 15.0f, 1e-4f);
  EXPECT_EQ(out[1].class_id, 1);  // flat 1 (query 0) before flat 3 (query 1): tie, lower index
  EXPECT_NEAR(out[1].x1, 40.0f, 1e-4f);
  EXPECT_EQ(out[2].class_id, 1);
  EXPECT_NEAR(out[2].x1, 0.0f, 1e-4f);
  EXPECT_NEAR(out[2].y2, 50.0f, 1e-4f);
  EXPECT_EQ(out[3].class_id, 0);  // flat 0, σ(0) = 0.5
  EXPECT_NEAR(out[3].score, 0.5f, 1e-6f);
  // More than Q·C requested: all of them.
  postprocess(logits, boxes, 100.0f, 50.0f, 300, out);
  EXPECT_EQ(out.size(), 6u);
}

// FDR can predict an inverted box (w < 0 or h < 0): reported with zero size at its centre,
// never with x2 < x1.
TEST(Postprocess, ReportsInvertedBoxesWithZeroSize) {
  const Tensor logits(Shape{2, 1}, {1.0f, 0.0f});
  const Tensor boxes(Shape{2, 4}, {0.5f, 0.4f, -0.02f, 0.1f,  //
                                   0.3f, 0.6f, 0.2f, -0.3f});
  std::vector<RawDetection> out;
  postprocess(logits, boxes, 100.0f, 50.0f, 2, out);
  ASSERT_EQ(out.size(), 2u);
  EXPECT_FLOAT_EQ(out[0].x1, 50.0f);
  EXPECT_FLOAT_EQ(out[0].x2, 50.0f);
  EXPECT_NEAR(out[0].y1, 17.5f, 1e-4f);
  EXPECT_NEAR(out[0].y2, 22.5f, 1e-4f);
  EXPECT_NEAR(out[1].x1, 20.0f, 1e-4f);
  EXPECT_NEAR(out[1].x2, 40.0f, 1e-4f);
  EXPECT_FLOAT_EQ(out[1].y1, 30.0f);
  EXPECT_FLOAT_EQ(out[1].y2, 30.0f);
}

// Hand-made detections, best first: a box repeated at IoU 0.8 is dropped, the same box of another
// class and a box overlapping at IoU 1/3 stay; at most max_keep survive, in their order.
TEST(Postprocess, SuppressOverlapsKeepsTheBestOfEachOverlap) {
  const std::vector<RawDetection> dets = {
      {0, 0, 10, 10, 0.9f, 0},    // kept
      {0, 0, 10, 8, 0.8f, 0},     // IoU 0.8 with the first: dropped
      {0, 0, 10, 8, 0.7f, 1},     // another class: kept
      {5, 0, 15, 10, 0.6f, 0},    // IoU 50 / 150 = 1/3 with the first: kept at 0.5
      {20, 20, 30, 30, 0.5f, 0},  // alone: kept
      {20, 20, 30, 30, 0.4f, 0},  // its twin: dropped
  };
  std::vector<RawDetection> out = dets;
  suppress_overlaps(out, 0.5f, 100);
  ASSERT_EQ(out.size(), 4u);
  EXPECT_EQ(out[0].score, 0.9f);
  EXPECT_EQ(out[1].score, 0.7f);
  EXPECT_EQ(out[2].score, 0.6f);
  EXPECT_EQ(out[3].score, 0.5f);
  out = dets;
  suppress_overlaps(out, 0.3f, 100);  // 1/3 > 0.3: the third box of class 0 goes too
  EXPECT_EQ(out.size(), 3u);
  out = dets;
  suppress_overlaps(out, 0.5f, 2);
  ASSERT_EQ(out.size(), 2u);
  EXPECT_EQ(out[1].score, 0.7f);
  // Zero-size boxes (inverted FDR boxes) overlap nothing.
  out = {{3, 3, 3, 3, 0.9f, 0}, {3, 3, 3, 3, 0.8f, 0}};
  suppress_overlaps(out, 0.5f, 100);
  EXPECT_EQ(out.size(), 2u);
}

TEST(DfineDecoder, RejectsWrongInput) {
  DfineDecoder dec = load_decoder();
  dec.prepare(8, 10, 4, 5);
  EXPECT_EQ(dec.num_queries(), 100);
  ThreadPool pool(1);
  Tensor p4(Shape{128, 8, 10}), p5(Shape{128, 4, 4}), logits, boxes;
  EXPECT_THROW(dec.forward(p4, p5, logits, boxes, pool), jfd3::Error);
}

// Once prepared (and after one frame has sized `out`), decoder and post-processor allocate nothing,
// on one thread and on two.
TEST(DfineDecoder, ForwardDoesNotAllocate) {
  DfineDecoder dec = load_decoder();
  const Tensor p4 = golden("512x640", "enc.P4"), p5 = golden("512x640", "enc.P5");
  dec.prepare(p4.dim(1), p4.dim(2), p5.dim(1), p5.dim(2));
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Tensor logits, boxes;
    std::vector<RawDetection> out;
    dec.forward(p4, p5, logits, boxes, pool);
    postprocess(logits, boxes, 640.0f, 512.0f, 300, out);
    const long in_decoder = allocations_during([&] { dec.forward(p4, p5, logits, boxes, pool); });
    const long in_post =
        allocations_during([&] { postprocess(logits, boxes, 640.0f, 512.0f, 300, out); });
    if (in_decoder < 0) GTEST_SKIP() << "allocations are only counted with glibc";
    EXPECT_EQ(in_decoder, 0) << threads << " thread(s)";
    EXPECT_EQ(in_post, 0) << threads << " thread(s)";
  }
}

TEST(DfineDecoder, Timing512x640) {
  DfineDecoder dec = load_decoder();
  const Tensor p4 = golden("512x640", "enc.P4"), p5 = golden("512x640", "enc.P5");
  dec.prepare(p4.dim(1), p4.dim(2), p5.dim(1), p5.dim(2));
  Tensor logits, boxes;
  std::vector<RawDetection> out;
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    double best = 1e30, best_post = 1e30;
    for (int run = 0; run < 7; ++run) {
      const auto t0 = std::chrono::steady_clock::now();
      dec.forward(p4, p5, logits, boxes, pool);
      const auto t1 = std::chrono::steady_clock::now();
      postprocess(logits, boxes, 640.0f, 512.0f, 300, out);
      const auto t2 = std::chrono::steady_clock::now();
      best = std::min(best, std::chrono::duration<double, std::milli>(t1 - t0).count());
      best_post = std::min(best_post, std::chrono::duration<double, std::milli>(t2 - t1).count());
    }
    std::printf("[timing] decoder 512x640, %d thread(s): %.2f ms, postprocess %.3f ms (min of 7)\n",
                threads, best, best_post);
  }
}

}  // namespace
