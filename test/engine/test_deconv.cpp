// Deconv2d (transposed conv) against the reference scatter loop over swept shapes: the MIMO-UNet
// k=4 s=2 pad=1 case, SCA's k=4 s=4, odd sizes, odd channel counts, groups, output padding, writes
// into a channel slice, 1 and 3 threads.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <sstream>

#include "jfd3/error.h"
#include "jfd3/kernels/deconv.h"

namespace {

using namespace jfd3;

struct Case {
  int cin, cout, k, stride, pad, out_pad, groups, h, w;
  Act act;
};

std::string describe(const Case& c) {
  std::ostringstream s;
  s << "cin=" << c.cin << " cout=" << c.cout << " k=" << c.k << " stride=" << c.stride
    << " pad=" << c.pad << " out_pad=" << c.out_pad << " groups=" << c.groups << " hw=" << c.h
    << "x" << c.w;
  return s.str();
}

Tensor random_tensor(Shape s, std::mt19937& rng) {
  std::normal_distribution<float> dist(0.0f, 1.0f);
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

TEST(Deconv2d, MatchesReferenceOverSweptShapes) {
  const Case cases[] = {
      {8, 4, 4, 2, 1, 0, 1, 8, 10, Act::kReLU},    // MIMO feat_extract.3
      {4, 2, 4, 2, 1, 0, 1, 7, 13, Act::kReLU},    // feat_extract.4, odd sizes
      {4, 2, 4, 2, 1, 0, 1, 5, 37, Act::kReLU},    // k4 s2 p1 fast path: vectors + both borders
      {3, 7, 4, 2, 1, 0, 1, 4, 26, Act::kNone},    // ... a 4 + 3 block of channels, 9-wide rows
      {1, 1, 4, 2, 1, 0, 1, 1, 9, Act::kSiLU},     // ... one input row, one vector exactly
      {2, 5, 4, 2, 1, 0, 1, 3, 1, Act::kNone},     // ... one column: borders only
      {16, 16, 4, 4, 0, 0, 1, 5, 6, Act::kNone},   // SCA deconv: 4x4 blocks
      {3, 5, 3, 2, 1, 1, 1, 9, 6, Act::kSiLU},     // odd kernel + output_padding
      {5, 7, 3, 1, 1, 0, 1, 6, 11, Act::kNone},    // stride 1 ("same")
      {6, 9, 4, 2, 1, 0, 3, 7, 8, Act::kGELU},     // grouped
      {1, 1, 5, 3, 2, 2, 1, 4, 5, Act::kReLU},     // stride 3, large pad
      {2, 3, 2, 2, 0, 0, 1, 1, 1, Act::kNone},     // 1x1 input
      {7, 3, 4, 2, 0, 0, 1, 3, 3, Act::kSigmoid},  // no padding: output 2n+2
  };
  std::mt19937 rng(7767517);
  for (const Case& c : cases) {
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      ConvWeights w;
      w.weight = random_tensor(Shape{c.cin, c.cout / c.groups, c.k, c.k}, rng);
      w.bias = random_tensor(Shape{c.cout}, rng);
      Deconv2dParams p = Deconv2dParams::make(c.stride, c.pad, c.groups);
      p.output_pad_h = p.output_pad_w = c.out_pad;
      Epilogue epi;
      epi.act = c.act;
      epi.post_scale = 0.75f;
      epi.post_bias = 0.25f;
      const Tensor x = random_tensor(Shape{c.cin, c.h, c.w}, rng);
      Deconv2d deconv(w, p, epi);
      const Shape out = deconv.output_shape(x.shape());
      ASSERT_EQ(out[1], (c.h - 1) * c.stride - 2 * c.pad + c.k + c.out_pad) << describe(c);
      Tensor y, ref(out);
      deconv.prepare(x.shape());
      deconv.forward(x, y, pool);
      deconv2d_ref(x, w, p, epi, ref);
      ASSERT_EQ(y.shape(), ref.shape()) << describe(c);
      for (int64_t i = 0; i < y.numel(); ++i) {
        ASSERT_NEAR(y[i], ref[i], 1e-4f * std::max(1.0f, std::abs(ref[i])))
            << describe(c) << " threads=" << threads << " at " << i;
      }
    }
  }
}

// The MIMO case spelled out (spec §2.0): one input pixel at (0,0) with k=4, s=2, pad=1 lands at
// out[2i−1+a, 2j−1+b], so the 2×2 output sees the taps a, b ∈ {1, 2}.
TEST(Deconv2d, MimoCaseByHand) {
  ConvWeights w;
  w.weight = Tensor(Shape{1, 1, 4, 4});
  for (int i = 0; i < 16; ++i) w.weight[i] = static_cast<float>(i);
  w.bias = Tensor(Shape{1}, {0.5f});
  const Tensor x(Shape{1, 1, 1}, {2.0f});
  Deconv2d deconv(w, Deconv2dParams::make(2, 1));
  ThreadPool pool(1);
  Tensor y;
  deconv.prepare(x.shape());
  deconv.forward(x, y, pool);
  ASSERT_EQ(y.shape(), (Shape{1, 2, 2}));
  EXPECT_FLOAT_EQ(y[0], 0.5f + 2.0f * w.weight[1 * 4 + 1]);
  EXPECT_FLOAT_EQ(y[1], 0.5f + 2.0f * w.weight[1 * 4 + 2]);
  EXPECT_FLOAT_EQ(y[2], 0.5f + 2.0f * w.weight[2 * 4 + 1]);
  EXPECT_FLOAT_EQ(y[3], 0.5f + 2.0f * w.weight[2 * 4 + 2]);
}

// Writing into channels [2, 2 + Cout) of a larger buffer leaves the other channels untouched.
TEST(Deconv2d, WritesIntoChannelSlice) {
  std::mt19937 rng(11);
  ConvWeights w;
  w.weight = random_tensor(Shape{4, 2, 4, 4}, rng);
  w.bias = random_tensor(Shape{2}, rng);
  const Tensor x = random_tensor(Shape{4, 5, 6}, rng);
  Deconv2d deconv(w, Deconv2dParams::make(2, 1), Epilogue{Act::kReLU, 1.0f, 0.0f});
  Tensor big(Shape{6, 10, 12});
  big.fill(-7.0f);
  ThreadPool pool(2);
  deconv.prepare(x.shape());
  deconv.forward(x, TensorView(big.data() + 2 * 120, Shape{2, 10, 12}), pool);
  Tensor ref(Shape{2, 10, 12});
  deconv2d_ref(x, w, Deconv2dParams::make(2, 1), Epilogue{Act::kReLU, 1.0f, 0.0f}, ref);
  for (int64_t i = 0; i < big.numel(); ++i) {
    const int64_t c = i / 120;
    if (c == 2 || c == 3) {
      ASSERT_NEAR(big[i], ref[i - 240], 1e-5f) << "at " << i;
    } else {
      ASSERT_EQ(big[i], -7.0f) << "channel " << c << " was written";
    }
  }
}

TEST(Deconv2d, RejectsMismatchedInput) {
  ConvWeights w;
  w.weight = Tensor(Shape{4, 2, 4, 4});
  w.bias = Tensor(Shape{2});
  Deconv2d deconv(w, Deconv2dParams::make(2, 1));
  EXPECT_THROW(deconv.output_shape(Shape{3, 8, 8}), jfd3::Error);
  deconv.prepare(Shape{4, 8, 8});
  ThreadPool pool(1);
  Tensor y;
  EXPECT_THROW(deconv.forward(Tensor(Shape{4, 8, 9}), y, pool), jfd3::Error);  // not prepared
  ConvWeights bad;
  bad.weight = Tensor(Shape{4, 2, 4, 4});
  bad.bias = Tensor(Shape{3});
  EXPECT_THROW(Deconv2d(bad, Deconv2dParams::make(2, 1)), jfd3::Error);
}

}  // namespace
