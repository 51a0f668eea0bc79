// MultiheadAttention against attention_ref over swept token counts, widths and head counts (with
// and without a position term, output aliasing the input, 1 and 3 threads), and load_mha's
// folding of the 1/√hd scale checked against nn.MultiheadAttention's formula written out on the
// raw in_proj weights of the reference model.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "jfd3/error.h"
#include "jfd3/kernels/attention.h"
#include "parity.h"

namespace {

using namespace jfd3;

Tensor random_tensor(Shape s, std::mt19937& rng, float stddev = 1.0f) {
  std::normal_distribution<float> dist(0.0f, stddev);
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

LinearWeights random_linear(int64_t in, int64_t out, std::mt19937& rng) {
  Tensor weight = random_tensor(Shape{out, in}, rng, 1.0f / std::sqrt(float(in)));
  return make_linear(std::move(weight), random_tensor(Shape{out}, rng, 0.1f), Precision::kFloat32);
}

TEST(MultiheadAttention, MatchesReferenceOverSweptShapes) {
  struct Case {
    int64_t tokens, d;
    int heads;
  };
  // Head widths 8, 16, 32 and 48 (one, two and three of the token GEMM's 16-wide panels, one
  // part-filled), token counts off its 6-row blocks and 16-key panels.
  const Case cases[] = {{1, 16, 2},   {5, 16, 1},    {17, 32, 4}, {33, 128, 8}, {20, 128, 8},
                        {100, 64, 8}, {300, 128, 8}, {26, 64, 2}, {13, 96, 2}};
  std::mt19937 rng(7767517);
  for (const Case& c : cases) {
    MhaWeights w;
    w.heads = c.heads;
    w.qk = random_linear(c.d, 2 * c.d, rng);
    w.v = random_linear(c.d, c.d, rng);
    w.out = random_linear(c.d, c.d, rng);
    // Scores of a few units, so the soft-max is neither flat nor one-hot.
    const Tensor x = random_tensor(Shape{c.tokens, c.d}, rng, 1.5f);
    const Tensor pos = random_tensor(Shape{c.tokens, c.d}, rng, 0.5f);
    MultiheadAttention mha(w);
    mha.prepare(c.tokens);
    for (bool with_pos : {false, true}) {
      const ConstTensorView p = with_pos ? pos.view() : ConstTensorView();
      Tensor ref(Shape{c.tokens, c.d});
      attention_ref(x, p, w, ref);
      for (int threads : {1, 3}) {
        ThreadPool pool(threads);
        Tensor y(Shape{c.tokens, c.d});
        mha.forward(x, p, y, pool);
        Tensor inplace = x;
        mha.forward(inplace, p, inplace, pool);
        // 2e-5: float32 rounding of two summation orders over 300 tokens of three GEMMs and a
        // soft-max (measured up to 1.1e-5 against the reference loop).
        for (int64_t i = 0; i < y.numel(); ++i) {
          ASSERT_NEAR(y[i], ref[i], 2e-5f * std::max(1.0f, std::abs(ref[i])))
              << "tokens=" << c.tokens << " d=" << c.d << " heads=" << c.heads
              << " pos=" << with_pos << " threads=" << threads << " at " << i;
          ASSERT_EQ(inplace[i], y[i]) << "y aliasing x, at " << i;
        }
      }
    }
  }
}

// nn.MultiheadAttention on the raw stored weights: q = (x+pos)Wqᵀ + bq, then q/√hd.
TEST(MultiheadAttention, LoadFoldsTheScaleLikeTorch) {
  const Weights w(jfd3::testing::reference_weights(), "decoder.decoder.layers.1.");
  const int64_t d = 128, hd = 16, t = 9;
  const MhaWeights mw = load_mha(w, "self_attn", d, 8);
  const Tensor in_w = w.get("self_attn.in_proj_weight", {3 * d, d});
  const Tensor in_b = w.get("self_attn.in_proj_bias", {3 * d});
  const Tensor out_w = w.get("self_attn.out_proj.weight", {d, d});
  const Tensor out_b = w.get("self_attn.out_proj.bias", {d});
  std::mt19937 rng(3);
  const Tensor x = random_tensor(Shape{t, d}, rng), pos = random_tensor(Shape{t, d}, rng, 0.3f);
  std::vector<double> q(t * d), k(t * d), v(t * d), o(t * d);
  for (int64_t i = 0; i < t; ++i) {
    for (int64_t r = 0; r < d; ++r) {
      double aq = in_b[r], ak = in_b[d + r], av = in_b[2 * d + r];
      for (int64_t c = 0; c < d; ++c) {
        const double xp = double(x[i * d + c]) + pos[i * d + c];
        aq += xp * in_w[r * d + c];
        ak += xp * in_w[(d + r) * d + c];
        av += double(x[i * d + c]) * in_w[(2 * d + r) * d + c];
      }
      q[i * d + r] = aq / std::sqrt(double(hd));
      k[i * d + r] = ak;
      v[i * d + r] = av;
    }
  }
  for (int64_t h = 0; h < 8; ++h) {
    for (int64_t i = 0; i < t; ++i) {
      std::vector<double> s(t);
      double m = -1e300, sum = 0.0;
      for (int64_t j = 0; j < t; ++j) {
        for (int64_t c = h * hd; c < (h + 1) * hd; ++c) s[j] += q[i * d + c] * k[j * d + c];
        m = std::max(m, s[j]);
      }
      for (double& e : s) sum += (e = std::exp(e - m));
      for (int64_t c = h * hd; c < (h + 1) * hd; ++c) {
        for (int64_t j = 0; j < t; ++j) o[i * d + c] += s[j] / sum * v[j * d + c];
      }
    }
  }
  MultiheadAttention mha(mw);
  mha.prepare(t);
  ThreadPool pool(2);
  Tensor y(Shape{t, d});
  mha.forward(x, pos, y, pool);
  for (int64_t i = 0; i < t; ++i) {
    for (int64_t r = 0; r < d; ++r) {
      double e = out_b[r];
      for (int64_t c = 0; c < d; ++c) e += o[i * d + c] * out_w[r * d + c];
      ASSERT_NEAR(y[i * d + r], e, 1e-4 * std::max(1.0, std::fabs(e)))
          << "token " << i << " ch " << r;
    }
  }
}

TEST(MultiheadAttention, RejectsUnpreparedShape) {
  std::mt19937 rng(4);
  MhaWeights w;
  w.heads = 2;
  w.qk = random_linear(8, 16, rng);
  w.v = random_linear(8, 8, rng);
  w.out = random_linear(8, 8, rng);
  MultiheadAttention mha(w);
  mha.prepare(4);
  ThreadPool pool(1);
  Tensor x(Shape{5, 8}), y(Shape{5, 8});
  EXPECT_THROW(mha.forward(x, ConstTensorView(), y, pool), jfd3::Error);
  w.heads = 3;
  EXPECT_THROW(MultiheadAttention{w}, jfd3::Error);
}

}  // namespace
