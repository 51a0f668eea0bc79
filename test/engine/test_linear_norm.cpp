// linear() and layer_norm() against their reference loops over swept shapes (odd sizes, 1 and 3
// threads, every activation; residual, clamp and in-place aliasing for the norm), plus the weight
// helpers (slice_linear, stack_linear) and LayerNorm's own formula on hand-checked values.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <sstream>

#include "jfd3/error.h"
#include "jfd3/kernels/linear.h"
#include "jfd3/kernels/norm.h"

namespace {

using namespace jfd3;

Tensor random_tensor(Shape s, std::mt19937& rng, float mean = 0.0f, float stddev = 1.0f) {
  std::normal_distribution<float> dist(mean, stddev);
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

LinearWeights random_linear(int64_t in, int64_t out, std::mt19937& rng) {
  Tensor weight = random_tensor(Shape{out, in}, rng, 0.0f, 1.0f / std::sqrt(float(in)));
  return make_linear(std::move(weight), random_tensor(Shape{out}, rng), Precision::kFloat32);
}

TEST(Linear, MatchesReferenceOverSweptShapes) {
  struct Case {
    int64_t tokens, in, out;
    Act act;
  };
  const Case cases[] = {
      {1, 1, 1, Act::kNone},         {7, 4, 256, Act::kSiLU},     {300, 128, 4, Act::kNone},
      {33, 20, 64, Act::kReLU},      {64, 64, 1, Act::kNone},     {301, 128, 288, Act::kNone},
      {17, 256, 256, Act::kSigmoid}, {129, 128, 512, Act::kGELU}, {5, 512, 128, Act::kNone},
      {1600, 128, 1, Act::kNone},
  };
  std::mt19937 rng(7767517);
  for (const Case& c : cases) {
    const LinearWeights w = random_linear(c.in, c.out, rng);
    const Tensor x = random_tensor(Shape{c.tokens, c.in}, rng);
    Tensor ref(Shape{c.tokens, c.out});
    linear_ref(x, w, c.act, ref);
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      Tensor y(Shape{c.tokens, c.out});
      linear(x, w, c.act, y, pool);
      for (int64_t i = 0; i < y.numel(); ++i) {
        ASSERT_NEAR(y[i], ref[i], 1e-5f * std::max(1.0f, std::abs(ref[i])))
            << "tokens=" << c.tokens << " in=" << c.in << " out=" << c.out << " act=" << int(c.act)
            << " threads=" << threads << " at " << i;
      }
    }
  }
}

TEST(Linear, SliceAndStack) {
  std::mt19937 rng(1);
  const LinearWeights a = random_linear(9, 5, rng), b = random_linear(9, 3, rng);
  const LinearWeights s = stack_linear(a, b, Precision::kFloat32);
  ASSERT_EQ(linear_float_weight(s).shape(), (Shape{8, 9}));
  const Tensor x = random_tensor(Shape{4, 9}, rng);
  Tensor ys(Shape{4, 8}), ya(Shape{4, 5}), yb(Shape{4, 3}), yback(Shape{4, 3});
  linear_ref(x, s, Act::kNone, ys);
  linear_ref(x, a, Act::kNone, ya);
  linear_ref(x, b, Act::kNone, yb);
  linear_ref(x, slice_linear(s, 5, 8, Precision::kFloat32), Act::kNone, yback);
  for (int64_t t = 0; t < 4; ++t) {
    for (int64_t o = 0; o < 5; ++o) EXPECT_EQ(ys[t * 8 + o], ya[t * 5 + o]);
    for (int64_t o = 0; o < 3; ++o) {
      EXPECT_EQ(ys[t * 8 + 5 + o], yb[t * 3 + o]);
      EXPECT_EQ(yback[t * 3 + o], yb[t * 3 + o]);
    }
  }
  EXPECT_THROW(slice_linear(s, 6, 9, Precision::kFloat32), jfd3::Error);
  EXPECT_THROW(stack_linear(a, random_linear(8, 2, rng), Precision::kFloat32), jfd3::Error);
}

TEST(Linear, RejectsMismatchedShapes) {
  std::mt19937 rng(2);
  const LinearWeights w = random_linear(6, 4, rng);
  ThreadPool pool(1);
  Tensor x(Shape{3, 5}), y(Shape{3, 4});
  EXPECT_THROW(linear(x, w, Act::kNone, y, pool), jfd3::Error);
  Tensor x2(Shape{3, 6}), y2(Shape{2, 4});
  EXPECT_THROW(linear_ref(x2, w, Act::kNone, y2), jfd3::Error);
}

TEST(LayerNorm, FormulaOnHandValues) {
  // v = [1, 2, 3, 6]: mean 3, biased variance (4 + 1 + 0 + 9)/4 = 3.5.
  LayerNormWeights w;
  w.weight = Tensor(Shape{4}, {1.0f, 2.0f, 1.0f, 0.5f});
  w.bias = Tensor(Shape{4}, {0.0f, 0.0f, 1.0f, 0.0f});
  const Tensor x(Shape{1, 4}, {0.5f, 1.0f, 4.0f, 2.0f});
  const Tensor r(Shape{1, 4}, {0.5f, 1.0f, -1.0f, 4.0f});
  Tensor y(Shape{1, 4});
  ThreadPool pool(1);
  layer_norm(x, r, w, y, pool);
  const float s = 1.0f / std::sqrt(3.5f + 1e-5f);
  EXPECT_NEAR(y[0], -2.0f * s, 1e-6f);
  EXPECT_NEAR(y[1], -1.0f * s * 2.0f, 1e-6f);
  EXPECT_NEAR(y[2], 0.0f * s + 1.0f, 1e-6f);
  EXPECT_NEAR(y[3], 3.0f * s * 0.5f, 1e-6f);
  // Clamp at 2.5: v = [1, 2, 2.5, 2.5], mean 2, variance (1 + 0 + 0.25 + 0.25)/4 = 0.375.
  layer_norm(x, r, w, y, pool, 2.5f);
  const float c = 1.0f / std::sqrt(0.375f + 1e-5f);
  EXPECT_NEAR(y[0], -1.0f * c, 1e-5f);
  EXPECT_NEAR(y[3], 0.5f * c * 0.5f, 1e-5f);
}

TEST(LayerNorm, MatchesReferenceOverSweptShapes) {
  std::mt19937 rng(7767517);
  for (int64_t d : {1, 7, 37, 128, 256}) {
    for (int64_t tokens : {1, 3, 65, 300}) {
      for (bool with_residual : {false, true}) {
        for (float clamp : {INFINITY, 0.75f}) {
          LayerNormWeights w;
          w.weight = random_tensor(Shape{d}, rng, 1.0f, 0.2f);
          w.bias = random_tensor(Shape{d}, rng, 0.0f, 0.1f);
          // Large offset and spread like the decoder memory (values up to ~500).
          const Tensor x = random_tensor(Shape{tokens, d}, rng, 200.0f, 100.0f);
          const Tensor r = random_tensor(Shape{tokens, d}, rng, -50.0f, 10.0f);
          const ConstTensorView rv = with_residual ? r.view() : ConstTensorView();
          Tensor ref(Shape{tokens, d});
          layer_norm_ref(x, rv, w, ref, clamp);
          std::ostringstream what;
          what << "d=" << d << " tokens=" << tokens << " residual=" << with_residual
               << " clamp=" << clamp;
          for (int threads : {1, 3}) {
            ThreadPool pool(threads);
            Tensor y(Shape{tokens, d});
            layer_norm(x, rv, w, y, pool, clamp);
            // In place on x and on the residual.
            Tensor xin = x, rin = r;
            layer_norm(xin, rv, w, xin, pool, clamp);
            if (with_residual) layer_norm(x, rin, w, rin, pool, clamp);
            for (int64_t i = 0; i < y.numel(); ++i) {
              ASSERT_NEAR(y[i], ref[i], 2e-5f * std::max(1.0f, std::abs(ref[i])))
                  << what.str() << " threads=" << threads << " at " << i;
              ASSERT_EQ(xin[i], y[i]) << what.str() << " in place on x, at " << i;
              if (with_residual) {
                ASSERT_EQ(rin[i], y[i]) << what.str() << " in place on r, at " << i;
              }
            }
          }
        }
      }
    }
  }
}

}  // namespace
