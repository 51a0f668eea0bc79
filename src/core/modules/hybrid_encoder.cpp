// HybridEncoder for N (jfd3_spec.md §2.5), deploy form (§3):
//
//   S4 = BN(Conv1×1 512→128)(C4)                          [128, h4, w4]   "enc.S4"
//   S5 = BN(Conv1×1 1024→128)(C5)                         [128, h5, w5]   "enc.S5"
//   A5 = AIFI(S5): t = tokens(S5) [h5·w5, 128], q = k = t + pos, v = t,
//        t = LN1(t + MHA(q, k, v)); t = LN2(t + Linear2(GELU(Linear1(t))))  "enc.aifi"
//   Y5 = lateral_convs.0(A5)                              1×1 conv+BN, no activation
//   P4 = fpn_blocks.0(concat[up2(Y5), S4])                [128, h4, w4]   "enc.P4"
//   P5 = pan_blocks.0(concat[SCDown(P4), Y5])             [128, h5, w5]   "enc.P5"
//
// Every concatenation is a channel-sliced buffer its producers write into directly: S4 and up2(Y5)
// go straight into `cat4`, Y5 and SCDown(P4) into `cat5`, and inside each RepNCSPELAN4 the four
// pieces y0‖y1‖y2‖y3 share one [298, h, w] buffer. All conv+BN pairs are folded at load, each
// VGGBlock's 1×1 branch is added into the centre tap of its 3×3 branch, and the two 1×1 input
// convs of a CSPLayer run as one stacked conv.
#include "jfd3/modules/hybrid_encoder.h"

#include <algorithm>
#include <cmath>

#include "jfd3/error.h"
#include "jfd3/kernels/attention.h"
#include "jfd3/kernels/conv.h"
#include "jfd3/kernels/elementwise.h"
#include "jfd3/kernels/linear.h"
#include "jfd3/kernels/norm.h"
#include "jfd3/kernels/resize.h"

namespace jfd3 {
namespace {

constexpr int64_t kHidden = 128;       // hidden_dim
constexpr int kHeads = 8;              // AIFI nhead
constexpr int64_t kFeedforward = 512;  // AIFI dim_feedforward
constexpr float kPeTemperature = 10000.0f;

const Epilogue kSiLU{Act::kSiLU};

// ConvNormLayer_fuse: conv (no bias, pad (k−1)/2) + BN folded, then `epi`.
Conv2d conv_norm(const Weights& w, const std::string& name, int64_t cin, int64_t cout, int k,
                 int stride, int groups, Epilogue epi) {
  ConvWeights cw = load_conv(w, name + ".conv", {cout, cin / groups, k, k}, name + ".norm");
  return Conv2d(std::move(cw), Conv2dParams::same((k - 1) / 2, stride, groups), epi);
}

// VGGBlock (RepConv): SiLU(BN(Conv3×3(x)) + BN(Conv1×1(x))) as one 3×3 conv with bias (spec §3).
Conv2d vgg_block(const Weights& w, const std::string& name, int64_t c) {
  ConvWeights w3 = load_conv(w, name + ".conv1.conv", {c, c, 3, 3}, name + ".conv1.norm");
  const ConvWeights w1 = load_conv(w, name + ".conv2.conv", {c, c, 1, 1}, name + ".conv2.norm");
  for (int64_t o = 0; o < c; ++o) {
    for (int64_t i = 0; i < c; ++i) {
      w3.weight[((o * c + i) * 3 + 1) * 3 + 1] += w1.weight[o * c + i];  // centre tap
    }
    w3.bias[o] += w1.bias[o];
  }
  return Conv2d(std::move(w3), Conv2dParams::same(1), kSiLU);
}

// Two convs over the same input as one: output channels of `a` first, then those of `b`.
ConvWeights stack_convs(const ConvWeights& a, const ConvWeights& b) {
  const int64_t na = a.weight.dim(0), nb = b.weight.dim(0);
  const int64_t per = a.weight.numel() / na;
  ConvWeights s;
  s.precision = a.precision;
  s.weight.reshape(Shape{na + nb, a.weight.dim(1), a.weight.dim(2), a.weight.dim(3)});
  s.bias.reshape(Shape{na + nb});
  std::copy(a.weight.data(), a.weight.data() + na * per, s.weight.data());
  std::copy(b.weight.data(), b.weight.data() + nb * per, s.weight.data() + na * per);
  std::copy(a.bias.data(), a.bias.data() + na, s.bias.data());
  std::copy(b.bias.data(), b.bias.data() + nb, s.bias.data() + na);
  return s;
}

// CSPLayer(cin → c, n = 2, expansion 1): out = VGG1(VGG0(conv1(x))) + conv2(x); conv3 = Identity.
struct CspLayer {
  int64_t c = 0;
  Conv2d conv12;  // conv1 ‖ conv2, 1×1 cin → 2c, SiLU
  Conv2d vgg[2];
  mutable Tensor ab;   // [2c, h, w]: a = conv1(x), b = conv2(x); later a = VGG1(...)
  mutable Tensor tmp;  // [c, h, w]: VGG0 output

  void load(const Weights& w, const std::string& name, int64_t cin, int64_t cout) {
    c = cout;
    const ConvWeights c1 = load_conv(w, name + ".conv1.conv", {c, cin, 1, 1}, name + ".conv1.norm");
    const ConvWeights c2 = load_conv(w, name + ".conv2.conv", {c, cin, 1, 1}, name + ".conv2.norm");
    conv12 = Conv2d(stack_convs(c1, c2), Conv2dParams{}, kSiLU);
    vgg[0] = vgg_block(w, name + ".bottlenecks.0", c);
    vgg[1] = vgg_block(w, name + ".bottlenecks.1", c);
  }
  void prepare(const Shape& in) {
    const Shape s{c, in[1], in[2]};
    conv12.prepare(in);
    vgg[0].prepare(s);
    vgg[1].prepare(s);
    ab.reshape(Shape{2 * c, in[1], in[2]});
    tmp.reshape(s);
  }
  void forward(ConstTensorView x, TensorView out, ThreadPool& pool) const {
    conv12.forward(x, ab.view(), pool);
    vgg[0].forward(channels(ab, 0, c), tmp.view(), pool);
    vgg[1].forward(tmp, channels(ab, 0, c), pool);
    const int64_t n = c * ab.dim(1) * ab.dim(2);
    const float* a = ab.data();
    const float* b = ab.data() + n;
    float* y = out.data();
    for (int64_t i = 0; i < n; ++i) y[i] = a[i] + b[i];
  }
};

// RepNCSPELAN4(c1 = 256, c2 = 128, c3 = 256, c4, n = 2), spec §2.5:
//   y = cv1(x); y0, y1 = y[:c3/2], y[c3/2:]; y2 = cv2.1(cv2.0(y1)); y3 = cv3.1(cv3.0(y2));
//   out = cv4(concat[y0, y1, y2, y3]).
struct RepNCSPELAN4 {
  int64_t c3 = 0, c4 = 0;
  Conv2d cv1, cv2_1, cv3_1, cv4;
  CspLayer cv2_0, cv3_0;
  mutable Tensor cat;  // [c3 + 2·c4, h, w] = y0 ‖ y1 ‖ y2 ‖ y3
  mutable Tensor tmp;  // [c4, h, w]: CSPLayer outputs

  void load(const Weights& w, const std::string& name, int64_t c1, int64_t c2) {
    c3 = 2 * kHidden;
    c4 = w.shape_of(name + ".cv2.0.conv1.conv.weight")[0];  // 21 for N
    cv1 = conv_norm(w, name + ".cv1", c1, c3, 1, 1, 1, kSiLU);
    cv2_0.load(w, name + ".cv2.0", c3 / 2, c4);
    cv2_1 = conv_norm(w, name + ".cv2.1", c4, c4, 3, 1, 1, kSiLU);
    cv3_0.load(w, name + ".cv3.0", c4, c4);
    cv3_1 = conv_norm(w, name + ".cv3.1", c4, c4, 3, 1, 1, kSiLU);
    cv4 = conv_norm(w, name + ".cv4", c3 + 2 * c4, c2, 1, 1, 1, kSiLU);
  }
  void prepare(const Shape& in) {
    const int64_t h = in[1], wd = in[2];
    cv1.prepare(in);
    cv2_0.prepare(Shape{c3 / 2, h, wd});
    cv2_1.prepare(Shape{c4, h, wd});
    cv3_0.prepare(Shape{c4, h, wd});
    cv3_1.prepare(Shape{c4, h, wd});
    cv4.prepare(Shape{c3 + 2 * c4, h, wd});
    cat.reshape(Shape{c3 + 2 * c4, h, wd});
    tmp.reshape(Shape{c4, h, wd});
  }
  void forward(ConstTensorView x, TensorView out, ThreadPool& pool) const {
    cv1.forward(x, channels(cat, 0, c3), pool);  // y0 ‖ y1
    cv2_0.forward(channels(cat, c3 / 2, c3 / 2), tmp.view(), pool);
    cv2_1.forward(tmp, channels(cat, c3, c4), pool);  // y2
    cv3_0.forward(channels(cat, c3, c4), tmp.view(), pool);
    cv3_1.forward(tmp, channels(cat, c3 + c4, c4), pool);  // y3
    cv4.forward(cat, out, pool);
  }
};

}  // namespace

struct HybridEncoder::Impl {
  // Weights (deploy form).
  Conv2d input_proj[2];
  MultiheadAttention self_attn;
  LinearWeights linear1, linear2;
  LayerNormWeights norm1, norm2;
  Conv2d lateral;
  RepNCSPELAN4 fpn, pan;
  Conv2d scdown_cv1, scdown_cv2;

  // Per size.
  int64_t h4 = 0, w4 = 0, h5 = 0, w5 = 0;
  Tensor pos;             // [h5·w5, 128] AIFI position embedding (§2.5.2)
  mutable Tensor s5;      // [128, h5, w5]
  mutable Tensor tokens;  // [h5·w5, 128]
  mutable Tensor attn;    // [h5·w5, 128]
  mutable Tensor ffn;     // [h5·w5, 512]
  mutable Tensor aifi;    // [128, h5, w5]
  mutable Tensor cat4;    // [256, h4, w4] = up2(Y5) ‖ S4
  mutable Tensor cat5;    // [256, h5, w5] = SCDown(P4) ‖ Y5
  mutable Tensor scdown;  // [128, h4, w4] SCDown's 1×1 output
};

HybridEncoder::HybridEncoder() : impl_(std::make_unique<Impl>()) {}
HybridEncoder::~HybridEncoder() = default;
HybridEncoder::HybridEncoder(HybridEncoder&&) noexcept = default;
HybridEncoder& HybridEncoder::operator=(HybridEncoder&&) noexcept = default;

void HybridEncoder::load(const Weights& w) {
  Impl& m = *impl_;
  // Plain conv + BN (not a ConvNormLayer_fuse: no activation, keys conv/norm).
  const int64_t in_ch[2] = {512, 1024};  // N config (spec §5 item 21)
  for (int l = 0; l < 2; ++l) {
    const std::string name = "input_proj." + std::to_string(l);
    m.input_proj[l] = Conv2d(
        load_conv(w, name + ".conv", {kHidden, in_ch[l], 1, 1}, name + ".norm"), Conv2dParams{});
  }
  const std::string aifi = "encoder.0.layers.0.";
  m.self_attn = MultiheadAttention(load_mha(w, aifi + "self_attn", kHidden, kHeads));
  m.linear1 = load_linear(w, aifi + "linear1", kHidden, kFeedforward);
  m.linear2 = load_linear(w, aifi + "linear2", kFeedforward, kHidden);
  m.norm1 = load_layer_norm(w, aifi + "norm1", kHidden);
  m.norm2 = load_layer_norm(w, aifi + "norm2", kHidden);
  m.lateral = conv_norm(w, "lateral_convs.0", kHidden, kHidden, 1, 1, 1, Epilogue{});
  m.fpn.load(w, "fpn_blocks.0", 2 * kHidden, kHidden);
  m.scdown_cv1 = conv_norm(w, "downsample_convs.0.0.cv1", kHidden, kHidden, 1, 1, 1, Epilogue{});
  m.scdown_cv2 =
      conv_norm(w, "downsample_convs.0.0.cv2", kHidden, kHidden, 3, 2, kHidden, Epilogue{});
  m.pan.load(w, "pan_blocks.0", 2 * kHidden, kHidden);
}

void HybridEncoder::prepare(int64_t h4, int64_t w4, int64_t h5, int64_t w5) {
  if (h4 <= 0 || w4 <= 0 || h4 != 2 * h5 || w4 != 2 * w5) {
    throw Error("encoder", "level sizes " + std::to_string(h4) + "x" + std::to_string(w4) +
                               " and " + std::to_string(h5) + "x" + std::to_string(w5) +
                               " are not a factor of 2 apart (input not a multiple of 32?)");
  }
  Impl& m = *impl_;
  m.h4 = h4, m.w4 = w4, m.h5 = h5, m.w5 = w5;
  const int64_t n5 = h5 * w5;
  m.input_proj[0].prepare(Shape{512, h4, w4});
  m.input_proj[1].prepare(Shape{1024, h5, w5});
  m.self_attn.prepare(n5);
  m.lateral.prepare(Shape{kHidden, h5, w5});
  m.fpn.prepare(Shape{2 * kHidden, h4, w4});
  m.scdown_cv1.prepare(Shape{kHidden, h4, w4});
  m.scdown_cv2.prepare(Shape{kHidden, h4, w4});
  if (m.scdown_cv2.output_shape(Shape{kHidden, h4, w4}) != Shape{kHidden, h5, w5}) {
    throw Error("encoder", "SCDown does not map " + std::to_string(h4) + "x" + std::to_string(w4) +
                               " to " + std::to_string(h5) + "x" + std::to_string(w5));
  }
  m.pan.prepare(Shape{2 * kHidden, h5, w5});

  // Position embedding in the (row, column) form of spec §2.5.2, with the reference's float32
  // operation order: ω_k = 1 / T^(k/32), then y·ω_k and x·ω_k.
  const int64_t pd = kHidden / 4;
  m.pos.reshape(Shape{n5, kHidden});
  for (int64_t y = 0; y < h5; ++y) {
    for (int64_t x = 0; x < w5; ++x) {
      float* p = m.pos.data() + (y * w5 + x) * kHidden;
      for (int64_t k = 0; k < pd; ++k) {
        const float omega = 1.0f / std::pow(kPeTemperature, float(k) / float(pd));
        const float ay = float(y) * omega, ax = float(x) * omega;
        p[k] = std::sin(ay);
        p[pd + k] = std::cos(ay);
        p[2 * pd + k] = std::sin(ax);
        p[3 * pd + k] = std::cos(ax);
      }
    }
  }
  m.s5.reshape(Shape{kHidden, h5, w5});
  m.tokens.reshape(Shape{n5, kHidden});
  m.attn.reshape(Shape{n5, kHidden});
  m.ffn.reshape(Shape{n5, kFeedforward});
  m.aifi.reshape(Shape{kHidden, h5, w5});
  m.cat4.reshape(Shape{2 * kHidden, h4, w4});
  m.cat5.reshape(Shape{2 * kHidden, h5, w5});
  m.scdown.reshape(Shape{kHidden, h4, w4});
}

void HybridEncoder::forward(ConstTensorView c4, ConstTensorView c5, Tensor& p4, Tensor& p5,
                            ThreadPool& pool, Trace* trace) const {
  const Impl& m = *impl_;
  if (c4.shape() != Shape{512, m.h4, m.w4} || c5.shape() != Shape{1024, m.h5, m.w5}) {
    throw Error("encoder", "inputs " + c4.shape().str() + ", " + c5.shape().str() +
                               " but prepared for " + Shape{512, m.h4, m.w4}.str() + ", " +
                               Shape{1024, m.h5, m.w5}.str());
  }
  const int64_t n5 = m.h5 * m.w5;
  const TensorView s4 = channels(m.cat4, kHidden, kHidden);  // S4 lives in the concat buffer
  m.input_proj[0].forward(c4, s4, pool);
  m.input_proj[1].forward(c5, m.s5.view(), pool);
  trace_put(trace, "enc.S4", s4);
  trace_put(trace, "enc.S5", m.s5);

  // AIFI: one post-norm transformer layer over the h5·w5 tokens of S5.
  transpose(m.s5.data(), kHidden, n5, m.tokens.data(), pool);    // [n5, 128] tokens
  m.self_attn.forward(m.tokens, m.pos, m.attn.view(), pool);     // [n5, 128]
  layer_norm(m.tokens, m.attn, m.norm1, m.tokens.view(), pool);  // t = LN1(t + MHA)
  linear(m.tokens, m.linear1, Act::kGELU, m.ffn.view(), pool);   // [n5, 512]
  linear(m.ffn, m.linear2, Act::kNone, m.attn.view(), pool);     // [n5, 128]
  layer_norm(m.tokens, m.attn, m.norm2, m.tokens.view(), pool);  // t = LN2(t + FFN)
  transpose(m.tokens.data(), n5, kHidden, m.aifi.data(), pool);  // [128, h5, w5]
  trace_put(trace, "enc.aifi", m.aifi);

  // Top-down: Y5 straight into the bottom-up concat, its ×2 upsampling into the top-down one.
  const TensorView y5 = channels(m.cat5, kHidden, kHidden);
  m.lateral.forward(m.aifi, y5, pool);
  resize_nearest_up(y5, 2, channels(m.cat4, 0, kHidden), pool);
  p4.reshape(Shape{kHidden, m.h4, m.w4});
  m.fpn.forward(m.cat4, p4.view(), pool);

  // Bottom-up: SCDown(P4) = depthwise 3×3 s2 (BN) ∘ 1×1 (BN), neither activated.
  m.scdown_cv1.forward(p4, m.scdown.view(), pool);
  m.scdown_cv2.forward(m.scdown, channels(m.cat5, 0, kHidden), pool);
  p5.reshape(Shape{kHidden, m.h5, m.w5});
  m.pan.forward(m.cat5, p5.view(), pool);
  trace_put(trace, "enc.P4", p4);
  trace_put(trace, "enc.P5", p5);
}

}  // namespace jfd3
