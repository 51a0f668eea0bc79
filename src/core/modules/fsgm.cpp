// Frequency structure guidance (jfd3_spec.md §2.3) in its deploy form (§3). x = stem [16,h,w],
// P = F3 [3,h,w], G = 4 groups of 2 channels, K1 = 5, K2 = 7:
//
//   hf      = guide_proj(HPF(P))                  [16,h,w]  HPF before the 1×1 (they commute)
//   key_map = hf ⊙ (σ(deconv(convpool(hf))) + σ(Wsa·HPF(P) + bsa))               SCA + CDSA
//   q       = 0.5·BN(Wq·x)                        [8,h,w]   (BN and 0.5 folded)
//   k       = BN(Wk·pool7(key_map))               [8,49]    (BN folded)
//   A[2g+c] = Wp·k[2g+c]                          [8,74]    factored weight_proj (§2.3.3)
//   L[g,n]  = bp + q[2g,n]·A[2g] + q[2g+1,n]·A[2g+1]        74 logits: 25 (5×5), 49 (7×7)
//   na[8m+2g+c] = NA-AV_{K_m}(softmax(L_m + rpb_m), x[8m+2g+c])       values = raw stem
//   fsgm    = BN(Wd·na) + LePE(x)                 LePE = one merged 7×7 depthwise with bias
//   out     = guide_proj_out(fsgm)                [16,h,w]  (replaces the stem, no residual)
#include "jfd3/modules/fsgm.h"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <string>
#include <utility>

#include "jfd3/error.h"
#include "jfd3/kernels/adaptive_pool.h"
#include "jfd3/kernels/conv.h"
#include "jfd3/kernels/hpf.h"
#include "jfd3/kernels/neighborhood_attention.h"

namespace jfd3 {
namespace {

constexpr int64_t kDim = 16;     // stem channels = prior channels after guide_proj
constexpr int64_t kHalf = 8;     // q / k channels
constexpr int64_t kGroups = 4;   // G; group g owns q/k channels {2g, 2g+1}
constexpr int kK1 = 5, kK2 = 7;  // small / large window
constexpr int64_t kCells = 49;   // 7×7 pooled keys
constexpr int64_t kLogits = kK1 * kK1 + kK2 * kK2;  // 74
constexpr float kScale = 0.5f;                      // head_dim^(−1/2) with head_dim = 16 / 4

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using ConstRowMap = Eigen::Map<const RowMatrix>;
using RowMap = Eigen::Map<RowMatrix>;
using Array = Eigen::Array<float, Eigen::Dynamic, 1>;

ConvWeights conv_only(Tensor weight) {
  ConvWeights c;
  c.bias = Tensor(Shape{weight.dim(0)});
  c.bias.fill(0.0f);
  c.weight = std::move(weight);
  return c;
}

// DilatedReparamBlock(16, 7) followed by lepe.1, merged into one depthwise 7×7 with bias (§3):
// each branch's BN folded into its kernel, dilated kernels spread out with zeros, centred, summed.
ConvWeights merged_lepe(const Weights& w) {
  ConvWeights merged = load_conv(w, "lepe.0.lk_origin", {kDim, 1, 7, 7}, "lepe.0.origin_bn");
  const struct { int k, r; } branches[] = {{5, 1}, {3, 1}, {3, 2}, {3, 3}};
  for (const auto& br : branches) {
    const std::string tag = "k" + std::to_string(br.k) + "_" + std::to_string(br.r);
    const ConvWeights b =
        load_conv(w, "lepe.0.dil_conv_" + tag, {kDim, 1, br.k, br.k}, "lepe.0.dil_bn_" + tag);
    const int pad = 3 - (br.r * (br.k - 1) + 1) / 2;  // centre the dense span in 7×7
    for (int64_t o = 0; o < kDim; ++o) {
      for (int a = 0; a < br.k; ++a) {
        for (int c = 0; c < br.k; ++c) {
          merged.weight[(o * 7 + pad + a * br.r) * 7 + pad + c * br.r] +=
              b.weight[(o * br.k + a) * br.k + c];
        }
      }
      merged.bias[o] += b.bias[o];
    }
  }
  fold_batchnorm(w.sub("lepe.1"), &merged);
  return merged;
}

// CDSA's pwconv1 (16→4, bias) → BN → pwconv2 (4→16, bias) has no non-linearity: one 1×1 16→16,
// and since its input is hf = Wg·HPF(P), also one 1×1 3→16 straight from the filtered prior:
//   Wsa = W2·W1'·Wg [16, 3],  bsa = W2·b1' + b2   (W1', b1' with sa.bn folded).
ConvWeights merged_cdsa(const Weights& w, const Tensor& guide_proj) {
  const ConvWeights c1 = load_conv(w, "frm.sa.pwconv1", {4, kDim, 1, 1}, "frm.sa.bn");
  const ConvWeights c2 = load_conv(w, "frm.sa.pwconv2", {kDim, 4, 1, 1});
  ConvWeights out;
  out.weight = Tensor(Shape{kDim, 3, 1, 1});
  out.bias = Tensor(Shape{kDim});
  for (int64_t o = 0; o < kDim; ++o) {
    double b = c2.bias[o];
    for (int64_t m = 0; m < 4; ++m) b += double(c2.weight[o * 4 + m]) * c1.bias[m];
    out.bias[o] = static_cast<float>(b);
    for (int64_t i = 0; i < 3; ++i) {
      double acc = 0.0;
      for (int64_t m = 0; m < 4; ++m) {
        for (int64_t c = 0; c < kDim; ++c) {
          acc += double(c2.weight[o * 4 + m]) * c1.weight[m * kDim + c] * guide_proj[c * 3 + i];
        }
      }
      out.weight[o * 3 + i] = static_cast<float>(acc);
    }
  }
  return out;
}

}  // namespace

struct Fsgm::Impl {
  // Weights (deploy form).
  Conv2d guide_proj;      // 1×1 3→16, no bias
  HpfParams hpf;          // frm.HPF: hard mask at σ(cutoff)
  Conv2d convpool;        // SCA: depthwise 4×4 stride 4 with bias
  Tensor deconv_w;        // SCA: ConvTranspose 4×4 stride 4, [Cin=16, Cout=16, 4, 4]
  Tensor deconv_bias;     // its bias repeated over each 4×4 block, [16·4·4]
  Conv2d cdsa;            // CDSA logits from HPF(P): 1×1 3→16 with bias (σ in the key pass)
  Conv2d query;           // 1×1 16→8, BN and 0.5 folded
  ConvWeights key;        // 1×1 16→8 after the pool, BN folded
  Tensor proj_w, proj_b;  // weight_proj [74, 49], [74]
  Tensor rpb1, rpb2;      // [4, 9, 9], [4, 13, 13]
  Conv2d dyconv;          // dyconv_proj: 1×1 16→16, BN folded
  Conv2d lepe;            // merged 7×7 depthwise with bias
  Conv2d proj_out;        // guide_proj_out: 1×1 16→16, no bias

  bool loaded = false;

  // Per-size state.
  int64_t h = 0, w = 0;
  HighPassFilter filter;
  AdaptiveAvgPool2d pool7{7};
  NaWindows win1, win2;
  mutable Tensor hf3;       // HPF(prior)            [3, h, w]
  mutable Tensor hf;        // guide_proj(hf3)       [16, h, w]
  mutable Tensor pooled;    // convpool(hf)          [16, h/4, w/4]
  mutable Tensor sa;        // CDSA logits, then σ   [16, h, w]
  mutable Tensor key_map;   //                       [16, h, w]
  mutable Tensor kpool;     // pool7(key_map)        [16, 7, 7]
  mutable Tensor k;         //                       [8, 7, 7]
  mutable Tensor a;         // factored weight_proj  [8, 74]
  mutable Tensor q;         //                       [8, h, w]
  mutable Tensor lepe_out;  //                       [16, h, w]
  mutable Tensor na;        // NA-AV output          [16, h, w]
  mutable Tensor fsgm;      // dyconv(na) + lepe     [16, h, w]

  void key_pass(ThreadPool& pool) const;
  void attention_pass(ConstTensorView x, ThreadPool& pool) const;
};

Fsgm::Fsgm() : impl_(new Impl) {}
Fsgm::~Fsgm() = default;
Fsgm::Fsgm(Fsgm&&) noexcept = default;
Fsgm& Fsgm::operator=(Fsgm&&) noexcept = default;

void Fsgm::load(const Weights& w) {
  Impl& m = *impl_;
  const Weights g = w.sub("guide");
  const Tensor guide_proj = w.get("guide_proj.weight", {kDim, 3, 1, 1});
  m.guide_proj = Conv2d(conv_only(guide_proj), Conv2dParams{});
  m.proj_out =
      Conv2d(conv_only(w.get("guide_proj_out.weight", {kDim, kDim, 1, 1})), Conv2dParams{});

  m.hpf = HpfParams{};  // the official hard mask; the metadata's "soft" variant is not wired here
  m.hpf.cutoff = g.scalar("frm.HPF.cutoff");
  m.convpool = Conv2d(load_conv(g, "frm.ca.convpool", {kDim, 1, 4, 4}),
                      Conv2dParams::same(0, 4, static_cast<int>(kDim)));
  m.deconv_w = g.get("frm.ca.deconv.weight", {kDim, kDim, 4, 4});
  const Tensor deconv_b = g.get("frm.ca.deconv.bias", {kDim});
  m.deconv_bias = Tensor(Shape{kDim * 16});
  for (int64_t i = 0; i < kDim * 16; ++i) m.deconv_bias[i] = deconv_b[i / 16];
  m.cdsa = Conv2d(merged_cdsa(g, guide_proj), Conv2dParams{});

  ConvWeights query = load_conv(g, "weight_query.0", {kHalf, kDim, 1, 1}, "weight_query.1");
  for (int64_t i = 0; i < query.weight.numel(); ++i) query.weight[i] *= kScale;
  for (int64_t i = 0; i < kHalf; ++i) query.bias[i] *= kScale;
  m.query = Conv2d(std::move(query), Conv2dParams{});
  m.key = load_conv(g, "weight_key.1", {kHalf, kDim, 1, 1}, "weight_key.2");
  m.proj_w = g.get("weight_proj.weight", {kLogits, kCells, 1, 1});
  m.proj_b = g.get("weight_proj.bias", {kLogits});
  m.rpb1 = g.get("rpb1", {kGroups, 2 * kK1 - 1, 2 * kK1 - 1});
  m.rpb2 = g.get("rpb2", {kGroups, 2 * kK2 - 1, 2 * kK2 - 1});
  m.dyconv =
      Conv2d(load_conv(g, "dyconv_proj.0", {kDim, kDim, 1, 1}, "dyconv_proj.1"), Conv2dParams{});
  m.lepe = Conv2d(merged_lepe(g), Conv2dParams::same(3, 1, static_cast<int>(kDim)));
  m.loaded = true;
  m.h = m.w = 0;
}

void Fsgm::prepare(int64_t h, int64_t w, Workspace* ws) {
  Impl& m = *impl_;
  if (!m.loaded) throw Error("backbone.guide", "prepare() called before load()");
  if (h < 8 || w < 8 || h % 4 != 0 || w % 4 != 0) {
    throw Error("backbone.guide",
                "the FSGM map must be at least 8x8 with sides divisible by 4 "
                "(7x7 windows, 4x4/stride-4 SCA), got " +
                    std::to_string(h) + "x" + std::to_string(w));
  }
  m.h = h;
  m.w = w;
  const Shape map16{kDim, h, w};
  m.guide_proj.prepare(Shape{3, h, w});
  m.filter = HighPassFilter(m.hpf);
  m.filter.prepare(3, h, w);
  m.convpool.prepare(map16);
  m.cdsa.prepare(Shape{3, h, w});
  m.query.prepare(map16);
  m.dyconv.prepare(map16);
  m.lepe.prepare(map16);
  m.proj_out.prepare(map16);
  m.pool7.prepare(map16);
  m.win1.prepare(kK1, h, w);
  m.win2.prepare(kK2, h, w);

  // Per-frame scratch only (the HPF's and the windows' tables stay in their objects).
  place_or_reshape(ws, m.hf3, Shape{3, h, w});
  place_or_reshape(ws, m.hf, map16);
  place_or_reshape(ws, m.pooled, Shape{kDim, h / 4, w / 4});
  place_or_reshape(ws, m.sa, map16);
  place_or_reshape(ws, m.key_map, map16);
  place_or_reshape(ws, m.kpool, Shape{kDim, 7, 7});
  place_or_reshape(ws, m.k, Shape{kHalf, 7, 7});
  place_or_reshape(ws, m.a, Shape{kHalf, kLogits});
  place_or_reshape(ws, m.q, Shape{kHalf, h, w});
  place_or_reshape(ws, m.lepe_out, map16);
  place_or_reshape(ws, m.na, map16);
  place_or_reshape(ws, m.fsgm, map16);
}

// key_map = hf ⊙ (σ(u) + σ(sa)) with the SCA deconv computed block by block: each pooled pixel
// (i, j) owns the 4×4 output block at (4i, 4j) of every channel (stride 4 = kernel 4, no overlap),
//   u[o, 4i+a, 4j+b] = bias[o] + Σ_c pooled[c, i, j]·W[c, o, a, b],
// i.e. one 256-vector Wᵀ·p + bias per block (W is stored [Cin, (Cout, a, b)]). σ(sa) is taken in a
// first pass over the whole map, in place.
void Fsgm::Impl::key_pass(ThreadPool& pool) const {
  const int64_t hw = h * w, h4 = h / 4, w4 = w / 4;
  constexpr int64_t kBlock = kDim * 16;  // (o, a, b) of one pooled pixel
  auto sigmoid_rows = [&](int64_t begin, int64_t end) {
    for (int64_t c = begin; c < end; ++c) {
      Eigen::Map<Array> z(sa.data() + c * hw, hw);
      z = -z;
      exp_inplace(z.data(), hw);
      z = (1.0f + z).inverse();
    }
  };
  pool.parallel_for(kDim, sigmoid_rows);
  using Weights16 = Eigen::Matrix<float, kDim, kBlock, Eigen::RowMajor>;
  using Vec = Eigen::Matrix<float, Eigen::Dynamic, 1>;
  const Eigen::Map<const Weights16> wt(deconv_w.data());
  auto block_rows = [&](int64_t begin, int64_t end) {
    alignas(64) float p_buf[kDim];
    alignas(64) float u_buf[kBlock];
    Eigen::Map<Eigen::Matrix<float, kDim, 1>> p(p_buf);
    Eigen::Map<Eigen::Matrix<float, kBlock, 1>> u(u_buf);
    for (int64_t i = begin; i < end; ++i) {
      for (int64_t j = 0; j < w4; ++j) {
        for (int64_t c = 0; c < kDim; ++c) p_buf[c] = pooled[(c * h4 + i) * w4 + j];
        u.noalias() = wt.transpose() * p;
        u += Eigen::Map<const Vec>(deconv_bias.data(), kBlock);
        u = -u;
        exp_inplace(u_buf, kBlock);
        u = (1.0f + u.array()).inverse().matrix();  // σ(u)
        for (int64_t o = 0; o < kDim; ++o) {
          for (int64_t a = 0; a < 4; ++a) {
            const int64_t off = (o * h + 4 * i + a) * w + 4 * j;
            const float* su = u_buf + (o * 4 + a) * 4;
            for (int64_t b = 0; b < 4; ++b) key_map[off + b] = hf[off + b] * (su[b] + sa[off + b]);
          }
        }
      }
    }
  };
  pool.parallel_for(h4, block_rows);
}

// Logits, soft-max and NA-AV for every (row, group, window). The logits are affine in the
// group's two q channels (the factored weight_proj), so na2d_row_affine makes them as it goes
// instead of reading a [K·K, w] map of them (stem + FSGM 22.9 → 19.1 ms at 1 thread, 14.4 →
// 12.9 ms at 2, 512×640, in one process).
void Fsgm::Impl::attention_pass(ConstTensorView x, ThreadPool& pool) const {
  const int64_t hw = h * w;
  pool.parallel_for(h, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      for (int64_t g = 0; g < kGroups; ++g) {
        const float* q0 = q.data() + (2 * g) * hw + i * w;
        const float* q1 = q0 + hw;
        for (int set = 0; set < 2; ++set) {
          const NaWindows& win = set == 0 ? win1 : win2;
          const int64_t m0 = set == 0 ? 0 : kK1 * kK1, span = 2 * win.kernel_size - 1;
          const float* a0 = a.data() + (2 * g) * kLogits + m0;
          const float* a1 = a0 + kLogits;
          const Tensor& rpb = set == 0 ? rpb1 : rpb2;
          const int64_t c = 8 * set + 2 * g;  // value / output channels c, c+1
          na2d_row_affine(win, rpb.data() + g * span * span, i, q0, q1, proj_b.data() + m0, a0, a1,
                          x.data() + c * hw, na.data() + c * hw);
        }
      }
    }
  });
}

void Fsgm::forward(ConstTensorView stem, ConstTensorView prior, Tensor& out, ThreadPool& pool,
                   Trace* trace) const {
  const Impl& m = *impl_;
  const Shape map16{kDim, m.h, m.w};
  if (m.h == 0 || stem.shape() != map16 || prior.shape() != Shape{3, m.h, m.w}) {
    throw Error("backbone.guide", "stem " + stem.shape().str() + " / prior " + prior.shape().str() +
                                      " but prepared for " + map16.str() + " / [3, " +
                                      std::to_string(m.h) + ", " + std::to_string(m.w) + "]");
  }
  // Frequency refinement of the prior.
  m.filter.forward(prior, m.hf3.view(), pool);
  m.guide_proj.forward(m.hf3, m.hf, pool);  // [16, h, w]
  trace_put(trace, "fsgm.hf", m.hf);
  m.convpool.forward(m.hf, m.pooled, pool);  // [16, h/4, w/4]
  m.cdsa.forward(m.hf3, m.sa, pool);         // [16, h, w]
  m.key_pass(pool);
  trace_put(trace, "fsgm.key_map", m.key_map);

  // Keys: k = Wk·pool7(key_map) + bk, then A = k·Wpᵀ (tiny; the calling thread does it).
  m.pool7.forward(m.key_map, m.kpool.view(), pool);
  {
    ConstRowMap wk(m.key.weight.data(), kHalf, kDim);
    ConstRowMap kp(m.kpool.data(), kDim, kCells);
    RowMap k(m.k.data(), kHalf, kCells);
    k.noalias() = wk * kp;
    for (int64_t c = 0; c < kHalf; ++c) k.row(c).array() += m.key.bias[c];
    ConstRowMap wp(m.proj_w.data(), kLogits, kCells);
    RowMap a(m.a.data(), kHalf, kLogits);
    a.noalias() = k * wp.transpose();
  }
  trace_put(trace, "fsgm.k", m.k);

  m.query.forward(stem, m.q, pool);  // [8, h, w]
  trace_put(trace, "fsgm.q", m.q);
  m.attention_pass(stem, pool);
  m.dyconv.forward(m.na, m.fsgm, pool);
  trace_put(trace, "fsgm.attn", m.fsgm);
  m.lepe.forward(stem, m.lepe_out, pool);
  trace_put(trace, "fsgm.lepe", m.lepe_out);
  {
    Eigen::Map<Array> f(m.fsgm.data(), m.fsgm.numel());
    f += Eigen::Map<const Array>(m.lepe_out.data(), m.lepe_out.numel());
  }
  trace_put(trace, "backbone.fsgm", m.fsgm);
  m.proj_out.forward(m.fsgm, out, pool);
  trace_put(trace, "backbone.guide_out", out);
}

}  // namespace jfd3
