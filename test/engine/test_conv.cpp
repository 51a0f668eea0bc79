// Conv2d (every algorithm it picks) against the reference loop, over swept shapes: odd channel
// counts, strides, dilations, groups, asymmetric padding, 1 and 3 threads.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <sstream>

#include "jfd3/error.h"
#include "jfd3/kernels/conv.h"

namespace {

using namespace jfd3;

struct Case {
  int cin, cout, k, stride, dilation, groups, h, w;
  int pt, pl, pb, pr;
  Act act;
};

std::string describe(const Case& c) {
  std::ostringstream s;
  s << "cin=" << c.cin << " cout=" << c.cout << " k=" << c.k << " stride=" << c.stride
    << " dil=" << c.dilation << " groups=" << c.groups << " hw=" << c.h << "x" << c.w
    << " pad=" << c.pt << "," << c.pl << "," << c.pb << "," << c.pr;
  return s.str();
}

Tensor random_tensor(Shape s, std::mt19937& rng) {
  std::normal_distribution<float> dist(0.0f, 1.0f);
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

ConvWeights random_weights(const Case& c, std::mt19937& rng) {
  ConvWeights w;
  w.weight = random_tensor(Shape{c.cout, c.cin / c.groups, c.k, c.k}, rng);
  w.bias = random_tensor(Shape{c.cout}, rng);
  return w;
}

TEST(Conv2d, MatchesReferenceOverSweptShapes) {
  const Case cases[] = {
      {3, 16, 3, 2, 1, 1, 17, 23, 1, 1, 1, 1, Act::kReLU},    // stem1: im2col (16 outputs), s2
      {16, 8, 2, 1, 1, 1, 12, 9, 0, 0, 1, 1, Act::kReLU},     // stem2a: pad right/bottom
      {2, 2, 3, 1, 1, 1, 15, 14, 1, 1, 1, 1, Act::kNone},     // UNet tiny: direct
      {8, 4, 3, 2, 1, 1, 16, 20, 1, 1, 1, 1, Act::kReLU},     // direct, stride 2
      {14, 4, 1, 1, 1, 1, 9, 11, 0, 0, 0, 0, Act::kNone},     // AFF 1x1: direct
      {33, 37, 1, 1, 1, 1, 7, 13, 0, 0, 0, 0, Act::kSiLU},    // 1x1 GEMM, odd channels
      {21, 21, 3, 1, 1, 1, 10, 9, 1, 1, 1, 1, Act::kSiLU},    // 3x3 im2col
      {32, 32, 3, 1, 1, 32, 11, 13, 1, 1, 1, 1, Act::kNone},  // depthwise
      {16, 16, 3, 1, 3, 16, 12, 12, 3, 3, 3, 3, Act::kNone},  // depthwise dilated 3
      {12, 12, 5, 2, 1, 12, 13, 17, 2, 2, 2, 2, Act::kReLU},  // depthwise 5x5 stride 2
      {16, 16, 4, 4, 1, 16, 16, 20, 0, 0, 0, 0, Act::kNone},  // SCA convpool 4x4 s4
      {12, 18, 3, 1, 2, 3, 14, 10, 2, 2, 2, 2, Act::kGELU},   // grouped + dilated
      // The register-blocked direct kernel (stride 1): rows wide enough for its 24-, 16- and
      // 8-pixel vectors, overlapping tail vectors and border vectors, every block remainder
      // (cout mod 4 = 1, 2, 3, 0).
      {3, 2, 3, 1, 1, 1, 9, 45, 1, 1, 1, 1, Act::kReLU},     // fe.0-like, 45 = 1+24+16+3+1
      {2, 3, 3, 1, 1, 1, 7, 40, 1, 1, 1, 1, Act::kNone},     // fe.5-like
      {8, 5, 3, 1, 1, 1, 6, 33, 1, 1, 1, 1, Act::kReLU},     // 5 = 4 + 1
      {4, 7, 3, 1, 1, 1, 5, 26, 1, 1, 1, 1, Act::kNone},     // 7 = 4 + 3
      {14, 2, 1, 1, 1, 1, 4, 37, 0, 0, 0, 0, Act::kReLU},    // AFF 1x1
      {3, 4, 3, 1, 2, 1, 8, 41, 2, 2, 2, 2, Act::kSiLU},     // dilated 2
      {2, 6, 3, 1, 1, 1, 6, 30, 0, 2, 1, 0, Act::kNone},     // asymmetric padding
      {2, 2, 5, 1, 1, 1, 7, 25, 0, 0, 0, 0, Act::kNone},     // no padding, 5x5: 3x21 out
      {24, 24, 5, 1, 1, 24, 9, 50, 2, 2, 2, 2, Act::kReLU},  // depthwise 5x5 stride 1
      {10, 10, 3, 1, 1, 2, 6, 35, 1, 1, 1, 1, Act::kNone},   // 2 groups of 5 -> 5
      {3, 8, 3, 1, 1, 1, 4, 5, 1, 1, 1, 1, Act::kNone},      // narrower than one vector
      // Two output rows per pass (blocks of one or two channels at stride 1, no dilation): odd
      // and even heights, grouped, depthwise, a kernel taller than the padding.
      {4, 4, 3, 1, 1, 2, 11, 37, 1, 1, 1, 1, Act::kSiLU},    // 2 groups of 2 -> 2, 11 rows
      {2, 2, 3, 1, 1, 1, 8, 27, 1, 1, 1, 1, Act::kReLU},     // 8 rows: pairs only
      {16, 16, 7, 1, 1, 16, 9, 40, 3, 3, 3, 3, Act::kNone},  // LePE-like 7x7 depthwise
      {2, 1, 3, 1, 1, 1, 1, 24, 1, 1, 1, 1, Act::kNone},     // one row: no pair
      // The same kernel at stride 2 (it loads 16 floats per 8 outputs and keeps the even ones):
      // 24-, 16- and 8-pixel vectors, tails, borders, both parities of the width and the padding.
      {3, 12, 3, 2, 1, 1, 9, 61, 1, 1, 1, 1, Act::kReLU},    // stem1-like: 31 = 1+24+5+1
      {16, 16, 3, 2, 1, 16, 8, 64, 1, 1, 1, 1, Act::kNone},  // depthwise downsample
      {4, 6, 2, 2, 1, 1, 6, 50, 0, 0, 0, 0, Act::kNone},     // 2x2 s2, no padding
      {3, 7, 3, 2, 2, 1, 10, 71, 2, 1, 0, 2, Act::kSiLU},    // dilated, asymmetric, 7 = 4+3
      {2, 4, 3, 2, 1, 1, 11, 39, 1, 1, 1, 1, Act::kReLU},    // UNet downsample, odd sizes
      {8, 8, 5, 2, 1, 8, 7, 48, 2, 2, 2, 2, Act::kNone},     // depthwise 5x5 s2
      // Border columns as vectors over a zero-padded row (maps at least a vector wide): one
      // vector wide, borders and tail overlapping, a 7×7's three-column borders, a 5×5 on the
      // 20-column map of the last stage, and a dilation too wide for the padded copy (scalar).
      {8, 8, 3, 1, 1, 1, 5, 8, 1, 1, 1, 1, Act::kReLU},        // wo = 8: one vector
      {4, 4, 3, 2, 1, 1, 6, 19, 1, 1, 1, 1, Act::kNone},       // stride 2, wo = 10
      {16, 16, 7, 1, 1, 16, 8, 11, 3, 3, 3, 3, Act::kNone},    // no inside vector
      {16, 16, 5, 1, 1, 16, 6, 20, 2, 2, 2, 2, Act::kSiLU},    // 2 + 16 inside + 2
      {12, 12, 5, 1, 1, 12, 5, 40, 2, 2, 2, 2, Act::kReLU},    // 2 + 24 + 8 + 4 tail + 2
      {2, 2, 3, 1, 30, 1, 4, 70, 30, 30, 30, 30, Act::kNone},  // span 68 > 64: scalar borders
      // The same-size kernel (K = 1, 2, 3; output as large as the input; at least 16 columns):
      // edge vectors only (16), an overlapping inside tail (17, 25, 41), 24 + 8 inside (48),
      // every block remainder, row pairs with odd heights, 16 input channels (its limit) and 17
      // (the generic kernel), the stem's 2×2 with its right/bottom padding.
      {2, 2, 3, 1, 1, 1, 7, 16, 1, 1, 1, 1, Act::kReLU},    // left + right edge vectors
      {4, 4, 3, 1, 1, 1, 5, 17, 1, 1, 1, 1, Act::kNone},    // 8 + overlapping tail + 8
      {8, 8, 3, 1, 1, 1, 6, 48, 1, 1, 1, 1, Act::kReLU},    // 8 + 24 + 8 + 8
      {3, 5, 3, 1, 1, 1, 9, 41, 1, 1, 1, 1, Act::kSiLU},    // 5 = 4 + 1, odd height
      {8, 3, 3, 1, 1, 1, 4, 25, 1, 1, 1, 1, Act::kNone},    // fe.5-like 8 -> 3
      {16, 4, 3, 1, 1, 1, 5, 33, 1, 1, 1, 1, Act::kReLU},   // 16 input channels
      {14, 2, 1, 1, 1, 1, 5, 37, 0, 0, 0, 0, Act::kNone},   // 1x1, row pairs, odd height
      {5, 7, 1, 1, 1, 1, 3, 16, 0, 0, 0, 0, Act::kReLU},    // 1x1, 7 = 4 + 3
      {17, 2, 1, 1, 1, 1, 4, 20, 0, 0, 0, 0, Act::kNone},   // 17 inputs: generic kernel
      {16, 8, 2, 1, 1, 1, 7, 19, 0, 0, 1, 1, Act::kReLU},   // stem2a-like 2x2
      {6, 2, 2, 1, 1, 1, 5, 40, 0, 0, 1, 1, Act::kNone},    // 2x2, row pairs
      {16, 16, 3, 1, 1, 1, 6, 40, 1, 1, 1, 1, Act::kReLU},  // stage-0-like: direct, not im2col
      {8, 16, 2, 1, 1, 1, 5, 27, 0, 0, 1, 1, Act::kNone},   // stem2b-like: direct, not im2col
      // The fixed kernel's 3×3 stride-2 halving convs (even width, at least 16 output columns):
      // left + right edge vectors (32), 8 + tail + 8 (40), 24 inside (80), odd heights, 16
      // inputs, depthwise (no padded copy), and an odd width (the generic kernel).
      {4, 8, 3, 2, 1, 1, 10, 32, 1, 1, 1, 1, Act::kReLU},    // fe.2-like, wo = 16
      {2, 4, 3, 2, 1, 1, 11, 40, 1, 1, 1, 1, Act::kNone},    // fe.1-like, odd height
      {16, 3, 3, 2, 1, 1, 7, 80, 1, 1, 1, 1, Act::kSiLU},    // 16 inputs, 3 outputs
      {24, 24, 3, 2, 1, 24, 9, 48, 1, 1, 1, 1, Act::kNone},  // depthwise downsample
      {8, 8, 3, 2, 1, 8, 6, 41, 1, 1, 1, 1, Act::kReLU},     // odd width: padded copy
      // im2col at stride 2: zero columns left and right of the copied ones, rows outside.
      {32, 16, 3, 2, 1, 1, 20, 26, 1, 1, 1, 1, Act::kReLU},  // stem3-like
      {24, 12, 3, 2, 2, 1, 15, 21, 2, 0, 1, 3, Act::kSiLU},  // dilated, asymmetric padding
      {20, 20, 3, 3, 1, 1, 13, 17, 1, 1, 1, 1, Act::kNone},  // stride 3
      // im2col with several column tiles per thread (k = 144: 432 columns a tile).
      {16, 24, 3, 1, 1, 1, 40, 60, 1, 1, 1, 1, Act::kReLU},
      // im2col on output widths a multiple of 8 (whole vectors per row): a part panel at the end,
      // stride 2, dilation, asymmetric padding, several tiles per thread.
      {24, 20, 3, 1, 1, 1, 7, 40, 1, 1, 1, 1, Act::kReLU},   // 280 columns: 11 panels + 16
      {32, 16, 3, 2, 1, 1, 12, 48, 1, 1, 1, 1, Act::kNone},  // stride 2, wo = 24
      {20, 24, 3, 1, 2, 1, 10, 16, 2, 2, 2, 2, Act::kSiLU},  // dilated 2, wo = 16
      {17, 18, 3, 2, 1, 1, 15, 32, 0, 1, 2, 1, Act::kReLU},  // stride 2, asymmetric, wo = 16
      {16, 24, 3, 1, 1, 1, 40, 64, 1, 1, 1, 1, Act::kNone},  // k = 144: several tiles
      // The float32 GEMM's blocks of 4 rows × 24 columns: rows 4 + 2 and 8 + 3, columns one
      // whole panel and two panels + 1, and a 1×1 with several tiles (k = 64: 1008 columns).
      {8, 6, 1, 1, 1, 1, 4, 6, 0, 0, 0, 0, Act::kSiLU},
      {9, 11, 1, 1, 1, 1, 7, 7, 0, 0, 0, 0, Act::kReLU},
      {64, 16, 1, 1, 1, 1, 45, 50, 0, 0, 0, 0, Act::kNone},
  };
  std::mt19937 rng(7767517);
  for (const Case& c : cases) {
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      const ConvWeights w = random_weights(c, rng);
      Conv2dParams p;
      p.stride_h = p.stride_w = c.stride;
      p.dilation = c.dilation;
      p.groups = c.groups;
      p.pad_top = c.pt;
      p.pad_left = c.pl;
      p.pad_bottom = c.pb;
      p.pad_right = c.pr;
      Epilogue epi;
      epi.act = c.act;
      epi.post_scale = 1.25f;
      epi.post_bias = -0.5f;
      const Tensor x = random_tensor(Shape{c.cin, c.h, c.w}, rng);
      Conv2d conv(w, p, epi);
      conv.prepare(x.shape());
      Tensor y, ref(conv.output_shape(x.shape()));
      conv.forward(x, y, pool);
      conv2d_ref(x, w, p, epi, ref);
      ASSERT_EQ(y.shape(), ref.shape()) << describe(c);
      for (int64_t i = 0; i < y.numel(); ++i) {
        ASSERT_NEAR(y[i], ref[i], 1e-4f * std::max(1.0f, std::abs(ref[i])))
            << describe(c) << " threads=" << threads << " algo=" << static_cast<int>(conv.algo())
            << " at " << i;
      }
    }
  }
}

// forward_add (a residual block's skip, added in the direct kernel's output pass and after the
// other algorithms) equals forward() followed by the add, to the bit, whatever the algorithm.
TEST(Conv2d, ForwardAddEqualsForwardThenAdd) {
  const Case cases[] = {
      {2, 2, 3, 1, 1, 1, 11, 37, 1, 1, 1, 1, Act::kNone},     // direct, row pairs, odd height
      {4, 4, 3, 1, 1, 1, 9, 30, 1, 1, 1, 1, Act::kReLU},      // direct, one row per pass
      {8, 8, 3, 2, 1, 1, 12, 26, 1, 1, 1, 1, Act::kNone},     // direct, stride 2
      {16, 16, 3, 1, 1, 16, 10, 21, 1, 1, 1, 1, Act::kNone},  // depthwise
      {40, 36, 1, 1, 1, 1, 7, 9, 0, 0, 0, 0, Act::kSiLU},     // 1x1 GEMM
      {21, 21, 3, 1, 1, 1, 10, 9, 1, 1, 1, 1, Act::kNone},    // im2col
  };
  std::mt19937 rng(20261217);
  for (const Case& c : cases) {
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      const ConvWeights w = random_weights(c, rng);
      Conv2dParams p = Conv2dParams::same(c.pt, c.stride, c.groups);
      Conv2d conv(w, p, Epilogue{c.act, 1.0f, 0.0f});
      const Tensor x = random_tensor(Shape{c.cin, c.h, c.w}, rng);
      conv.prepare(x.shape());
      const Tensor residual = random_tensor(conv.output_shape(x.shape()), rng);
      Tensor expected, y(residual.shape());
      conv.forward(x, expected, pool);
      for (int64_t i = 0; i < expected.numel(); ++i) expected[i] += residual[i];
      conv.forward_add(x, residual, y, pool);
      for (int64_t i = 0; i < y.numel(); ++i) {
        ASSERT_EQ(y[i], expected[i]) << describe(c) << " threads=" << threads
                                     << " algo=" << static_cast<int>(conv.algo()) << " at " << i;
      }
      Tensor wrong(Shape{c.cout, 1, 1});
      EXPECT_THROW(conv.forward_add(x, wrong, y, pool), jfd3::Error) << describe(c);
    }
  }
}

// Which algorithm Conv2d picks for k×k convs with 16 outputs or fewer: the direct kernel where it
// has a fixed-size variant at stride 1 (faster than im2col there, conv.cpp), im2col otherwise.
TEST(Conv2d, SmallStrideOneConvsWithAFixedKernelRunDirect) {
  const struct {
    int cin, cout, k, stride, h, w, pad_before, pad_after;
    Conv2d::Algo algo;
  } cases[] = {
      {16, 16, 3, 1, 40, 60, 1, 1, Conv2d::Algo::kDirect},      // the backbone's stage 0
      {8, 16, 2, 1, 40, 60, 0, 1, Conv2d::Algo::kDirect},       // the stem's 2×2
      {16, 32, 3, 1, 40, 60, 1, 1, Conv2d::Algo::kIm2colGemm},  // more than 16 outputs
      {3, 16, 3, 2, 40, 60, 1, 1, Conv2d::Algo::kIm2colGemm},   // stride 2
      {16, 16, 3, 1, 40, 12, 1, 1, Conv2d::Algo::kIm2colGemm},  // narrower than 16 columns
      {17, 16, 3, 1, 40, 60, 1, 1, Conv2d::Algo::kIm2colGemm},  // more than 16 inputs
  };
  std::mt19937 rng(5);
  for (const auto& c : cases) {
    ConvWeights w;
    w.weight = random_tensor(Shape{c.cout, c.cin, c.k, c.k}, rng);
    w.bias = random_tensor(Shape{c.cout}, rng);
    Conv2dParams p = Conv2dParams::same(c.pad_before, c.stride);
    p.pad_bottom = p.pad_right = c.pad_after;
    Conv2d conv(w, p, Epilogue{});
    conv.prepare(Shape{c.cin, c.h, c.w});
    EXPECT_EQ(conv.algo(), c.algo) << c.cin << "->" << c.cout << " k=" << c.k << " w=" << c.w;
  }
  // bf16 weights keep their GEMM. Where the CPU cannot run it, prepare() refuses (the direct
  // kernel, float32, would have been accepted), so the choice shows on every host.
  ConvWeights w;
  w.weight = random_tensor(Shape{16, 16, 3, 3}, rng);
  w.bias = random_tensor(Shape{16}, rng);
  w.precision = Precision::kBfloat16;
  Conv2d conv(w, Conv2dParams::same(1), Epilogue{});
  if (precision_supported(Precision::kBfloat16)) {
    conv.prepare(Shape{16, 40, 60});
    EXPECT_EQ(conv.algo(), Conv2d::Algo::kIm2colGemm);
  } else {
    EXPECT_THROW(conv.prepare(Shape{16, 40, 60}), jfd3::Error);
  }
}

TEST(Conv2d, RejectsMismatchedInput) {
  ConvWeights w;
  w.weight = Tensor(Shape{4, 3, 3, 3});
  w.bias = Tensor(Shape{4});
  Conv2d conv(w, Conv2dParams::same(1));
  EXPECT_THROW(conv.output_shape(Shape{2, 8, 8}), jfd3::Error);
  EXPECT_THROW(conv.output_shape(Shape{3, 8}), jfd3::Error);
}

}  // namespace
