// deform_attn() against deform_attn_ref over swept level sizes (odd, 1×1, non-square), point
// counts, head counts and widths, with sampling locations inside, on and beyond the borders; and
// the grid_sample semantics (align_corners = False, zero padding, one soft-max over all levels)
// on hand-computed values.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <sstream>

#include "jfd3/error.h"
#include "jfd3/kernels/deform_attn.h"

namespace {

using namespace jfd3;

Tensor random_tensor(Shape s, std::mt19937& rng, float lo, float hi) {
  std::uniform_real_distribution<float> dist(lo, hi);
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

TEST(DeformAttn, MatchesReferenceOverSweptShapes) {
  struct Case {
    int heads, hd, queries;
    int levels;
    int64_t h[3], w[3];
    int points[3];
  };
  const Case cases[] = {
      {8, 16, 13, 2, {8, 4, 0}, {10, 5, 0}, {6, 6, 0}},      // the decoder, 128x160
      {8, 16, 300, 2, {32, 16, 0}, {40, 20, 0}, {6, 6, 0}},  // the decoder, 512x640
      {1, 4, 7, 1, {1, 0, 0}, {1, 0, 0}, {3, 0, 0}},         // a single pixel
      {2, 3, 9, 3, {5, 3, 1}, {7, 2, 4}, {1, 4, 2}},         // odd everything
      {4, 8, 5, 2, {3, 9, 0}, {11, 2, 0}, {5, 1, 0}},
  };
  std::mt19937 rng(7767517);
  for (const Case& c : cases) {
    DeformAttnParams p;
    p.heads = c.heads;
    p.offset_scale = 0.5f;
    p.num_levels = c.levels;
    int64_t tokens = 0;
    for (int l = 0; l < c.levels; ++l) {
      p.levels[l] = {c.h[l], c.w[l], tokens, c.points[l]};
      tokens += c.h[l] * c.w[l];
    }
    const int total = p.total_points();
    const int64_t d = int64_t(c.heads) * c.hd;
    const Tensor memory = random_tensor(Shape{tokens + 3, d}, rng, -2.0f, 2.0f);  // spare rows
    // Boxes anywhere from the border to the centre; offsets large enough to leave the map.
    Tensor ref = random_tensor(Shape{c.queries, 4}, rng, 0.0f, 1.0f);
    for (int64_t q = 0; q < c.queries; ++q) {
      ref[q * 4 + 2] *= 0.8f;
      ref[q * 4 + 3] *= 0.8f;
    }
    const Tensor sampling =
        random_tensor(Shape{c.queries, int64_t(c.heads) * total * 3}, rng, -6.0f, 6.0f);
    Tensor expected(Shape{c.queries, d});
    deform_attn_ref(memory, ref, sampling, p, expected);
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      Tensor out(Shape{c.queries, d});
      deform_attn(memory, ref, sampling, p, out, pool);
      for (int64_t i = 0; i < out.numel(); ++i) {
        std::ostringstream what;
        what << "heads=" << c.heads << " hd=" << c.hd << " levels=" << c.levels
             << " threads=" << threads << " query " << i / d << " ch " << i % d;
        ASSERT_NEAR(out[i], expected[i], 2e-5f * std::max(1.0f, std::abs(expected[i])))
            << what.str();
      }
    }
  }
}

// One head, hd = 1, one level 2×3 with values v(y, x) = 10·y + x, plus a 1×1 level with value 100.
class DeformAttnHand : public ::testing::Test {
 protected:
  void SetUp() override {
    p.heads = 1;
    p.offset_scale = 0.5f;
    p.num_levels = 2;
    p.levels[0] = {2, 3, 0, 1};
    p.levels[1] = {1, 1, 6, 1};
    memory = Tensor(Shape{7, 1}, {0.0f, 1.0f, 2.0f, 10.0f, 11.0f, 12.0f, 100.0f});
  }
  // Samples with both points at (u, v) given by ref = (u, v, 0, 0) (no offset effect) and
  // attention logits (l0, l1).
  float sample(float u, float v, float l0, float l1) {
    const Tensor ref(Shape{1, 4}, {u, v, 0.0f, 0.0f});
    const Tensor s(Shape{1, 6}, {0.0f, 0.0f, 0.0f, 0.0f, l0, l1});
    Tensor out(Shape{1, 1});
    ThreadPool pool(1);
    deform_attn(memory, ref, s, p, out, pool);
    Tensor out_ref(Shape{1, 1});
    deform_attn_ref(memory, ref, s, p, out_ref);
    EXPECT_NEAR(out[0], out_ref[0], 1e-5f);
    return out[0];
  }
  DeformAttnParams p;
  Tensor memory;
};

TEST_F(DeformAttnHand, GridSampleSemantics) {
  const float big = -1e4f;  // soft-max weight 0 for the second point
  // Pixel centres: u = (x + 0.5)/w, v = (y + 0.5)/h read exactly v(y, x).
  EXPECT_NEAR(sample(0.5f / 3, 0.25f, 0.0f, big), 0.0f, 1e-5f);
  EXPECT_NEAR(sample(2.5f / 3, 0.75f, 0.0f, big), 12.0f, 1e-5f);
  // Half way between (0,0) and (1,1): (0 + 1 + 10 + 11)/4.
  EXPECT_NEAR(sample(1.0f / 3, 0.5f, 0.0f, big), 5.5f, 1e-5f);
  // The map's corner (u, v) = (0, 0) is pixel (−0.5, −0.5): only v(0,0) with weight 1/4; zero
  // padding supplies the other three taps.
  const Tensor edge_memory = memory;
  memory[0] = 8.0f;
  EXPECT_NEAR(sample(0.0f, 0.0f, 0.0f, big), 2.0f, 1e-5f);
  memory = edge_memory;
  // Entirely outside: nothing.
  EXPECT_NEAR(sample(-0.5f, 0.5f, 0.0f, big), 0.0f, 1e-6f);
  EXPECT_NEAR(sample(0.5f, 1.5f, 0.0f, big), 0.0f, 1e-6f);
  // One soft-max across the levels: equal logits split 1/2 : 1/2 between v(1, 2) and the 1×1
  // level, read there at pixel (1/3, 1/4): only its own tap, weight (1 − 1/3)·(1 − 1/4).
  EXPECT_NEAR(sample(2.5f / 3, 0.75f, 0.0f, 0.0f),
              0.5f * 12.0f + 0.5f * (2.0f / 3.0f) * 0.75f * 100.0f, 1e-4f);
  // Logits (0, ln 3): weights 1/4 and 3/4.
  EXPECT_NEAR(sample(2.5f / 3, 0.75f, 0.0f, std::log(3.0f)),
              0.25f * 12.0f + 0.75f * (2.0f / 3.0f) * 0.75f * 100.0f, 1e-4f);
}

TEST_F(DeformAttnHand, OffsetsScaleWithTheBoxAndThePointCount) {
  // One point on level 0 with a box of (w, h) = (0.6, 0.5): ℓ = r.xy + Δ·(1/1)·r.wh·0.5.
  const Tensor ref(Shape{1, 4}, {0.5f / 3, 0.25f, 0.6f, 0.5f});
  // Δ chosen to move one pixel right, Δx·0.6·0.5 = 1/3 -> Δx = 10/9, and one pixel down,
  // Δy·0.5·0.5 = 1/2 -> Δy = 2: from v(0, 0) to v(1, 1).
  const Tensor s(Shape{1, 6}, {10.0f / 9.0f, 2.0f, 0.0f, 0.0f, 0.0f, -1e4f});
  Tensor out(Shape{1, 1});
  ThreadPool pool(1);
  deform_attn(memory, ref, s, p, out, pool);
  EXPECT_NEAR(out[0], 11.0f, 1e-4f);
}

TEST(DeformAttn, RejectsMismatchedShapes) {
  DeformAttnParams p;
  p.heads = 2;
  p.num_levels = 1;
  p.levels[0] = {2, 2, 0, 3};
  ThreadPool pool(1);
  Tensor memory(Shape{4, 8}), ref(Shape{3, 4}), s(Shape{3, 17}), out(Shape{3, 8});
  EXPECT_THROW(deform_attn(memory, ref, s, p, out, pool), jfd3::Error);
  p.levels[0] = {3, 2, 0, 3};  // 6 rows > 4 in memory
  Tensor s2(Shape{3, 18});
  EXPECT_THROW(deform_attn(memory, ref, s2, p, out, pool), jfd3::Error);
}

}  // namespace
