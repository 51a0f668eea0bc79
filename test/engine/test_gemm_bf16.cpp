// The bf16 GEMM paths of Conv2d and Linear (Precision::kBfloat16): exact against the reference loop
// run on the same bf16-rounded weights and inputs (the kernel's products of two bf16 are exact in
// float32, so only the float32 summation order differs), close to the float32 result, and the
// detector's detections on a real frame close to float32's. Needs an AVX512-BF16 CPU; elsewhere the
// tests check that bf16 is refused with the reason instead.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <opencv2/imgcodecs.hpp>
#include <random>
#include <sstream>

#include "jfd3/detector.h"
#include "jfd3/error.h"
#include "jfd3/kernels/conv.h"
#include "jfd3/kernels/linear.h"

namespace {

using namespace jfd3;

// float → nearest bf16 (ties to even), back to float: what the kernel multiplies.
float round_bf16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, sizeof u);
  u += 0x7fffu + ((u >> 16) & 1u);
  u &= 0xffff0000u;
  std::memcpy(&f, &u, sizeof f);
  return f;
}

Tensor rounded(const Tensor& t) {
  Tensor r(t.shape());
  for (int64_t i = 0; i < t.numel(); ++i) r[i] = round_bf16(t[i]);
  return r;
}

Tensor random_tensor(Shape s, std::mt19937& rng) {
  std::normal_distribution<float> dist(0.0f, 1.0f);
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

struct Case {
  int cin, cout, k, stride, h, w;
};

TEST(GemmBf16, ConvMatchesTheReferenceOnRoundedOperands) {
  if (!precision_supported(Precision::kBfloat16)) {
    GTEST_SKIP() << "this CPU has no AVX512-BF16 (RefusedWithoutTheInstructions covers it)";
  }
  const Case cases[] = {
      {33, 37, 1, 1, 7, 13},    // 1×1: rows 37 = 4·8 + 5, odd depth, 91 columns = 2·32 + 27
      {16, 8, 1, 1, 4, 8},      // one row block, exactly one column block
      {64, 48, 1, 1, 40, 50},   // several threads' chunks
      {1024, 16, 1, 1, 9, 30},  // deep: 128-column tiles, 270 columns = 2 tiles + 14
      {3, 32, 3, 2, 17, 23},    // im2col, depth 27 (odd), stride 2
      {21, 21, 3, 1, 10, 9},    // im2col, depth 189
      {128, 24, 3, 1, 12, 14},  // im2col, depth 1152: tiles of 96 columns
  };
  std::mt19937 rng(20261216);
  for (const Case& c : cases) {
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      ConvWeights w;
      w.weight = random_tensor(Shape{c.cout, c.cin, c.k, c.k}, rng);
      w.bias = random_tensor(Shape{c.cout}, rng);
      w.precision = Precision::kBfloat16;
      const Conv2dParams p = Conv2dParams::same(c.k / 2, c.stride);
      Epilogue epi;
      epi.act = Act::kSiLU;
      const Tensor x = random_tensor(Shape{c.cin, c.h, c.w}, rng);
      Conv2d conv(w, p, epi);
      conv.prepare(x.shape());
      std::ostringstream what;
      what << "cin=" << c.cin << " cout=" << c.cout << " k=" << c.k << " s=" << c.stride
           << " threads=" << threads;
      ASSERT_TRUE(conv.runs_bf16()) << what.str() << " algo " << static_cast<int>(conv.algo());
      Tensor y;
      conv.forward(x, y, pool);

      ConvWeights wr = w;
      wr.weight = rounded(w.weight);
      Tensor ref_rounded(y.shape()), ref_float(y.shape()), magnitude(y.shape());
      conv2d_ref(rounded(x), wr, p, epi, ref_rounded);
      conv2d_ref(x, w, p, epi, ref_float);
      // Σ|w|·|x| per output: each product is off by at most two roundings of 2^-9 relative
      // (≤ 2^-8 together), and SiLU's slope is below 1.1.
      ConvWeights wa = w;
      Tensor xa = x;
      for (int64_t i = 0; i < wa.weight.numel(); ++i) wa.weight[i] = std::abs(wa.weight[i]);
      for (int64_t i = 0; i < xa.numel(); ++i) xa[i] = std::abs(xa[i]);
      wa.bias.fill(0.0f);
      conv2d_ref(xa, wa, p, Epilogue{}, magnitude);
      double worst_vs_float = 0.0;  // in units of the bound
      for (int64_t i = 0; i < y.numel(); ++i) {
        ASSERT_NEAR(y[i], ref_rounded[i], 1e-4f * std::max(1.0f, std::abs(ref_rounded[i])))
            << what.str() << " at " << i;
        const double bound = 1.1 * std::ldexp(double(magnitude[i]), -8) + 1e-5;
        worst_vs_float = std::max(worst_vs_float, std::abs(y[i] - ref_float[i]) / bound);
      }
      EXPECT_LE(worst_vs_float, 1.0) << what.str();
    }
  }
}

struct LinearCase {
  int tokens, in, out;
};

// linear() in bf16 (the token-major kernel): against linear_ref on the rounded operands, and
// within the rounding bound of the float32 result.
TEST(GemmBf16, LinearMatchesTheReferenceOnRoundedOperands) {
  if (!precision_supported(Precision::kBfloat16)) {
    GTEST_SKIP() << "this CPU has no AVX512-BF16 (RefusedWithoutTheInstructions covers it)";
  }
  const LinearCase cases[] = {
      {1, 32, 4},       // one token: a row block of 1 + 7 zero rows; the smallest bf16 depth
      {7, 33, 37},      // odd depth (the scalar pair tail), 37 outputs = 32 + 5
      {300, 128, 288},  // the decoder's sampling linear
      {300, 512, 128},  // its FFN's second linear: 16-float conversion steps only
      {45, 1024, 9},    // the deepest the stack block takes
  };
  std::mt19937 rng(20261216);
  for (const LinearCase& c : cases) {
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      const Tensor weight = random_tensor(Shape{c.out, c.in}, rng);
      const Tensor bias = random_tensor(Shape{c.out}, rng);
      const LinearWeights w = make_linear(weight, bias, Precision::kBfloat16);
      std::ostringstream what;
      what << "tokens=" << c.tokens << " in=" << c.in << " out=" << c.out << " threads=" << threads;
      ASSERT_NE(w.bf16, nullptr) << what.str();
      const Tensor x = random_tensor(Shape{c.tokens, c.in}, rng);
      Tensor y(Shape{c.tokens, c.out}), ref_rounded(y.shape()), ref_float(y.shape());
      linear(x, w, Act::kSiLU, y, pool);
      linear_ref(rounded(x), make_linear(rounded(weight), bias, Precision::kFloat32), Act::kSiLU,
                 ref_rounded);
      linear_ref(x, make_linear(weight, bias, Precision::kFloat32), Act::kSiLU, ref_float);
      for (int64_t t = 0; t < c.tokens; ++t) {
        for (int64_t o = 0; o < c.out; ++o) {
          const int64_t i = t * c.out + o;
          ASSERT_NEAR(y[i], ref_rounded[i], 1e-4f * std::max(1.0f, std::abs(ref_rounded[i])))
              << what.str() << " at " << t << ", " << o;
          double magnitude = 0.0;  // Σ|w|·|x|: the bound of the conv test above
          for (int64_t k = 0; k < c.in; ++k) {
            magnitude += std::abs(double(weight[o * c.in + k]) * x[t * c.in + k]);
          }
          EXPECT_LE(std::abs(y[i] - ref_float[i]), 1.1 * std::ldexp(magnitude, -8) + 1e-5)
              << what.str() << " at " << t << ", " << o;
        }
      }
    }
  }
}

// Which linears take the bf16 copy: depth ≥ kMinBf16Depth, and slices / stacks keep the precision.
TEST(GemmBf16, LinearPrecisionFollowsTheWeights) {
  if (!precision_supported(Precision::kBfloat16)) {
    GTEST_SKIP() << "this CPU has no AVX512-BF16 (RefusedWithoutTheInstructions covers it)";
  }
  std::mt19937 rng(5);
  const LinearWeights shallow = make_linear(random_tensor(Shape{8, kMinBf16Depth - 1}, rng),
                                            random_tensor(Shape{8}, rng), Precision::kBfloat16);
  EXPECT_EQ(shallow.bf16, nullptr);  // the box heads' 4-input layers stay float32
  const LinearWeights fp32 = make_linear(random_tensor(Shape{8, 64}, rng),
                                         random_tensor(Shape{8}, rng), Precision::kFloat32);
  EXPECT_EQ(fp32.bf16, nullptr);
  const LinearWeights deep = make_linear(random_tensor(Shape{8, 64}, rng),
                                         random_tensor(Shape{8}, rng), Precision::kBfloat16);
  ASSERT_NE(deep.bf16, nullptr);
  // A packed linear keeps only the bf16 copy (the RSS of a bf16 model); its size stays known.
  EXPECT_EQ(deep.weight.rank(), 0);
  EXPECT_EQ(deep.in_features(), 64);
  EXPECT_EQ(deep.out_features(), 8);
  EXPECT_NE(shallow.f32, nullptr);
  EXPECT_EQ(shallow.in_features(), kMinBf16Depth - 1);
  // Slicing and stacking read float32 rows: made in the precision asked for, refused once packed.
  EXPECT_NE(slice_linear(fp32, 2, 6, Precision::kBfloat16).bf16, nullptr);
  EXPECT_NE(stack_linear(fp32, fp32, Precision::kBfloat16).bf16, nullptr);
  EXPECT_EQ(slice_linear(fp32, 0, 4, Precision::kFloat32).bf16, nullptr);
  EXPECT_THROW(slice_linear(deep, 2, 6, Precision::kBfloat16), jfd3::Error);
  EXPECT_THROW(stack_linear(fp32, deep, Precision::kBfloat16), jfd3::Error);
}

// The bf16 GEMM keeps only its packed weights; preparing for another input size afterwards
// (a camera that changes resolution) still runs, on the same packed copy.
TEST(GemmBf16, ConvReleasesItsFloatWeightsAndPreparesAgain) {
  if (!precision_supported(Precision::kBfloat16)) {
    GTEST_SKIP() << "this CPU has no AVX512-BF16 (RefusedWithoutTheInstructions covers it)";
  }
  std::mt19937 rng(8);
  ThreadPool pool(2);
  ConvWeights w;
  w.weight = random_tensor(Shape{24, 16, 3, 3}, rng);
  w.bias = random_tensor(Shape{24}, rng);
  w.precision = Precision::kBfloat16;
  const Conv2dParams p = Conv2dParams::same(1, 2);
  Conv2d conv(w, p);
  ASSERT_EQ(conv.weights().weight.rank(), 4);  // not yet prepared
  Tensor y;
  for (const Shape& in : {Shape{16, 12, 10}, Shape{16, 7, 20}}) {
    const Tensor x = random_tensor(in, rng);
    conv.prepare(x.shape());
    ASSERT_TRUE(conv.runs_bf16());
    EXPECT_EQ(conv.weights().weight.rank(), 0);
    conv.forward(x, y, pool);
    ConvWeights wr = w;
    wr.weight = rounded(w.weight);
    Tensor ref(y.shape());
    conv2d_ref(rounded(x), wr, p, Epilogue{}, ref);
    for (int64_t i = 0; i < y.numel(); ++i) {
      ASSERT_NEAR(y[i], ref[i], 1e-4f * std::max(1.0f, std::abs(ref[i])))
          << in.str() << " at " << i;
    }
  }
}

TEST(GemmBf16, DirectConvsStayFloat32) {
  ConvWeights w;
  w.weight = Tensor(Shape{2, 2, 3, 3});
  w.weight.fill(0.5f);
  w.bias = Tensor(Shape{2});
  w.bias.fill(0.0f);
  w.precision = Precision::kBfloat16;
  Conv2d conv(w, Conv2dParams::same(1));
  conv.prepare(Shape{2, 8, 8});  // the UNet's tiny convs: the direct kernel, no GEMM
  EXPECT_EQ(conv.algo(), Conv2d::Algo::kDirect);
  EXPECT_FALSE(conv.runs_bf16());
}

TEST(GemmBf16, RefusedWithoutTheInstructions) {
  Precision p;
  ASSERT_TRUE(parse_precision("bf16", &p));
  EXPECT_EQ(p, Precision::kBfloat16);
  ASSERT_TRUE(parse_precision("fp32", &p));
  EXPECT_EQ(p, Precision::kFloat32);
  EXPECT_FALSE(parse_precision("int8", &p));
  EXPECT_TRUE(precision_supported(Precision::kFloat32));
  if (precision_supported(Precision::kBfloat16)) {
    GTEST_SKIP() << "this CPU has AVX512-BF16: the refusal cannot happen here";
  }
  DetectorOptions o;
  o.model_path = std::string(JFD3_SOURCE_DIR) + "/models/jfd3_n.safetensors";
  o.precision = Precision::kBfloat16;
  try {
    Detector det(o);
    FAIL() << "bf16 accepted on a CPU without AVX512-BF16";
  } catch (const jfd3::Error& e) {
    EXPECT_NE(std::string(e.what()).find("AVX512-BF16"), std::string::npos) << e.what();
  }
}

// The shipped model on a real frame of the bundled clip: every float32 detection scoring ≥ 0.05
// has a bf16 detection of the same class within 1 px and 0.02 of its score.
TEST(GemmBf16, DetectorAgreesWithFloat32OnARealFrame) {
  if (!precision_supported(Precision::kBfloat16)) {
    GTEST_SKIP() << "this CPU has no AVX512-BF16 (RefusedWithoutTheInstructions covers it)";
  }
  const cv::Mat frame = cv::imread(
      std::string(JFD3_SOURCE_DIR) + "/test/fixtures/IR_DRONE_025_f100.png", cv::IMREAD_UNCHANGED);
  ASSERT_FALSE(frame.empty());
  DetectorOptions o;
  o.model_path = std::string(JFD3_SOURCE_DIR) + "/models/jfd3_n.safetensors";
  o.threads = 2;
  o.max_detections = 300;
  Detector fp32(o);
  o.precision = Precision::kBfloat16;
  Detector bf16(o);
  DetectionResult a, b;
  fp32.detect(frame, a);
  bf16.detect(frame, b);
  int compared = 0;
  double worst_score = 0.0, worst_box = 0.0;
  for (const Detection& d : a.detections) {
    if (d.score < 0.05f) break;
    double best = 1e9, score_diff = 1.0;
    for (const Detection& e : b.detections) {
      if (e.class_id != d.class_id) continue;
      const double dist = std::max({std::abs(e.x_min - d.x_min), std::abs(e.y_min - d.y_min),
                                    std::abs(e.x_max - d.x_max), std::abs(e.y_max - d.y_max)});
      if (dist < best) {
        best = dist;
        score_diff = std::abs(e.score - d.score);
      }
    }
    worst_box = std::max(worst_box, best);
    worst_score = std::max(worst_score, score_diff);
    ++compared;
  }
  std::printf("bf16 vs fp32: %d detections >= 0.05, worst box %.3f px, worst score %.4f\n",
              compared, worst_box, worst_score);
  ASSERT_GT(compared, 0);
  EXPECT_LT(worst_box, 1.0);
  EXPECT_LT(worst_score, 0.02);
}

}  // namespace
