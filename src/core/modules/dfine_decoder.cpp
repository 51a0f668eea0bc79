// D-FINE decoder for N (jfd3_spec.md §2.6), inference path only (§3: no denoising, no auxiliary
// or pre-score heads, dec_score_head / LQE of the last layer only; pre_bbox_head is kept because
// it gives r_init).
//
// Query selection (§2.6.1), T = h4·w4 + h5·w5 tokens, Q = min(300, T):
//   M = concat(tokens(P4), tokens(P5))                             [T, 128]  "dec.memory"
//   O = LN(Linear(M ⊙ valid))                                      [T, 128]  "dec.enc_output"
//   L = enc_score_head(O)                                          [T, C]    "dec.enc_logits"
//   idx = top-Q of max_c L                                         [Q]       "dec.topk_idx"
//   t = O[idx]; r⁰ = σ(enc_bbox_head(t) + anchor_logit[idx])      [Q, 128], [Q, 4]
// Layer i = 0, 1, 2 (§2.6.2), then FDR (§2.6.3); traced as "dec.layer{i}.t / .corners / .box":
//   qpos = clamp(query_pos_head(r), ±10)
//   t = norm1(t + MHA(t + qpos, t + qpos, t))
//   ca = deform_attn(M, r, [sampling_offsets ‖ attention_weights](t + qpos))
//   γ = σ(gate([t, ca])); t = gateway.norm(γ₁ ⊙ t + γ₂ ⊙ ca)
//   t = norm3(clamp(t + linear2(act(linear1(t))), ±65504))
//   i = 0: r_init = σ(pre_bbox_head(t) + logit_eps(r⁰))                  "dec.r_init"
//   corners = dec_bbox_head.i(t + t_prev) + corners_prev                 [Q, 132]
//   d_e = Σ_n softmax(corners[33e : 33e + 33])_n · W(n)                   e = l, t, r, b
//   box = distance2bbox(r_init, d)                                       [Q, 4]
//   i = 2: logits = dec_score_head.2(t) + LQE(corners)                   [Q, C]  "dec.logits"
//   otherwise r = box, t_prev = t, corners_prev = corners.
#include "jfd3/modules/dfine_decoder.h"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include "jfd3/error.h"
#include "jfd3/kernels/attention.h"
#include "jfd3/kernels/deform_attn.h"
#include "jfd3/kernels/elementwise.h"
#include "jfd3/kernels/linear.h"
#include "jfd3/kernels/norm.h"
#include "jfd3/kernels/topk.h"

namespace jfd3 {
namespace {

constexpr int64_t kHidden = 128;
constexpr int kHeads = 8;
constexpr int64_t kFeedforward = 512;
constexpr int kLayers = 3;
constexpr int kLevels = 2;
constexpr int kPointsPerLevel = 6;  // num_points [6, 6]
constexpr int64_t kMaxQueries = 300;
constexpr int64_t kRegMax = 32;
constexpr int64_t kBins = kRegMax + 1;  // 33 bins per edge
constexpr int64_t kCorners = 4 * kBins;
constexpr int kLqeTopK = 4;
constexpr int64_t kLqeIn = 4 * (kLqeTopK + 1);  // 20
constexpr int64_t kLqeHidden = 64;
constexpr float kQueryPosClamp = 10.0f;
constexpr float kFfnClamp = 65504.0f;  // fp16 range, kept for fidelity
constexpr float kAnchorGrid = 0.05f;
constexpr float kAnchorEps = 0.01f;
constexpr float kLogitEps = 1e-5f;

// MLP(in, hidden, out, L): L linears, `act` after all but the last (spec §2.6).
struct Mlp {
  LinearWeights layers[3];
  int num_layers = 0;
  Act act = Act::kSiLU;
  mutable Tensor hidden[2];  // [rows, hidden]

  void load(const Weights& w, const std::string& name, int64_t in, int64_t hid, int64_t out, int n,
            Act a) {
    num_layers = n;
    act = a;
    for (int i = 0; i < n; ++i) {
      const int64_t li = i == 0 ? in : hid, lo = i == n - 1 ? out : hid;
      layers[i] = load_linear(w, name + ".layers." + std::to_string(i), li, lo);
    }
  }
  void prepare(int64_t rows) {
    for (Tensor& h : hidden) h.reshape(Shape{rows, layers[0].out_features()});
  }
  // x [n, in] -> y [n, out]; the hidden activations use rows [row0, row0 + n) of the scratch, so
  // disjoint row ranges may run concurrently.
  void forward(ConstTensorView x, TensorView y, ThreadPool& pool, int64_t row0 = 0) const {
    const int64_t n = x.dim(0);
    ConstTensorView in = x;
    for (int i = 0; i < num_layers - 1; ++i) {
      const TensorView h(hidden[i % 2].data() + row0 * hidden[i % 2].dim(1),
                         Shape{n, hidden[i % 2].dim(1)});
      linear(in, layers[i], act, h, pool);
      in = h;
    }
    linear(in, layers[num_layers - 1], Act::kNone, y, pool);
  }
};

struct DecoderLayer {
  MultiheadAttention self_attn;
  LayerNormWeights norm1;
  LinearWeights sampling;  // sampling_offsets [192] ‖ attention_weights [96], both read t + qpos
  LinearWeights gate;      // [256, 256] over [t, ca]
  LayerNormWeights gate_norm;
  LinearWeights linear1, linear2;
  LayerNormWeights norm3;
};

// σ(x) with PyTorch's formula; fine at both tails for float.
inline float logistic(float x) { return 1.0f / (1.0f + std::exp(-x)); }

// logit_eps of spec §2.6.3 (inverse_sigmoid with eps 1e-5 after clipping to [0, 1]).
inline float logit_eps(float x) {
  x = std::min(std::max(x, 0.0f), 1.0f);
  return std::log(std::max(x, kLogitEps) / std::max(1.0f - x, kLogitEps));
}

// Rows [r0, r0 + n) of a [rows, D] table.
TensorView rows(Tensor& t, int64_t r0, int64_t n) {
  return TensorView(t.data() + r0 * t.dim(1), Shape{n, t.dim(1)});
}
TensorView rows(TensorView t, int64_t r0, int64_t n) {
  return TensorView(t.data() + r0 * t.dim(1), Shape{n, t.dim(1)});
}

}  // namespace

struct DfineDecoder::Impl {
  Act act = Act::kSiLU;
  int64_t num_classes = 0;
  float reg_scale = 4.0f;  // c
  float project[kBins];    // W(n), spec §2.6.3

  // Query selection.
  LinearWeights enc_proj, enc_score;
  LayerNormWeights enc_norm;
  Mlp enc_bbox_head;
  // Decoder.
  Mlp query_pos_head, pre_bbox_head;
  Mlp dec_bbox_head[kLayers];
  DecoderLayer layers[kLayers];
  LinearWeights score_head;  // dec_score_head.2
  Mlp lqe;                   // lqe_layers.2.reg_conf

  // Per size.
  int64_t h4 = 0, w4 = 0, h5 = 0, w5 = 0, tokens = 0, queries = 0;
  DeformAttnParams deform;
  Tensor anchor_logit;         // [T, 4], +inf where invalid
  std::vector<uint8_t> valid;  // [T]
  bool all_valid = true;
  mutable std::vector<int64_t> idx;           // [Q]
  mutable std::vector<int64_t> topk_scratch;  // [T]
  mutable Tensor memory;                      // [T, 128]
  mutable Tensor enc_out;                     // [T, 128]
  mutable Tensor enc_logits;                  // [T, C]
  mutable Tensor enc_best;                    // [T] max over classes
  mutable Tensor idx_float;                   // [Q] (trace only)
  mutable Tensor t;                           // [Q, 128] target
  mutable Tensor ref;                         // [Q, 4] r
  mutable Tensor ref_logit;                   // [Q, 4]
  mutable Tensor r_init;                      // [Q, 4]
  mutable Tensor qpos;                        // [Q, 128]
  mutable Tensor z;                           // [Q, 128] t + qpos, later t + t_prev
  mutable Tensor attn;          // [Q, 128] self-attention, later the cross-attention output
  mutable Tensor samp;          // [Q, 288]
  mutable Tensor tc;            // [Q, 256] [t, ca]
  mutable Tensor gamma;         // [Q, 256]
  mutable Tensor ffn;           // [Q, 512]
  mutable Tensor f;             // [Q, 128]
  mutable Tensor t_prev;        // [Q, 128]
  mutable Tensor corners;       // [Q, 132]
  mutable Tensor corners_prev;  // [Q, 132]
  mutable Tensor probs;         // [Q, 132] per-edge soft-max of corners
  mutable Tensor lqe_in;        // [Q, 20]
  mutable Tensor lqe_out;       // [Q, 1]

  // Every step after the decoder self-attention works row by row, so each of these runs one range
  // of tokens / queries with the single-threaded `serial` pool while the caller's pool splits the
  // rows: one parallel region per stage instead of one per kernel. A pool of one thread runs
  // inline and touches no shared state, so the tasks may all use it at once.
  mutable ThreadPool serial{1};

  void token_rows(int64_t r0, int64_t n) const;
  void selection_rows(int64_t r0, int64_t n) const;
  void query_pos_rows(int64_t r0, int64_t n) const;
  void layer_rows(int i, int64_t r0, int64_t n, TensorView boxes, TensorView logits) const;
  void decode_rows(int64_t r0, int64_t n, TensorView box) const;
  void quality_rows(int64_t r0, int64_t n) const;
};

// O = LN(Linear(M ⊙ valid)), L = enc_score_head(O), best = max_c L for tokens [r0, r0 + n).
void DfineDecoder::Impl::token_rows(int64_t r0, int64_t n) const {
  const TensorView o = rows(enc_out, r0, n);
  linear(rows(memory, r0, n), enc_proj, Act::kNone, o, serial);
  if (!all_valid) {
    // M ⊙ valid: a zeroed token projects to the bias alone.
    for (int64_t i = 0; i < n; ++i) {
      if (!valid[r0 + i]) {
        std::copy(enc_proj.bias.data(), enc_proj.bias.data() + kHidden, o.row(i));
      }
    }
  }
  layer_norm(o, ConstTensorView(), enc_norm, o, serial);
  const TensorView l = rows(enc_logits, r0, n);
  linear(o, enc_score, Act::kNone, l, serial);
  const int64_t c = num_classes;
  for (int64_t i = 0; i < n; ++i) enc_best[r0 + i] = *std::max_element(l.row(i), l.row(i) + c);
}

// content = O[idx], r⁰ = σ(enc_bbox_head(content) + anchor_logit[idx]), and layer 0's qpos.
void DfineDecoder::Impl::selection_rows(int64_t r0, int64_t n) const {
  for (int64_t q = r0; q < r0 + n; ++q) {
    const float* src = enc_out.data() + idx[q] * kHidden;
    std::copy(src, src + kHidden, t.data() + q * kHidden);
  }
  enc_bbox_head.forward(rows(t, r0, n), rows(ref_logit, r0, n), serial, r0);
  for (int64_t q = r0; q < r0 + n; ++q) {
    for (int k = 0; k < 4; ++k) {
      ref[q * 4 + k] = logistic(ref_logit[q * 4 + k] + anchor_logit[idx[q] * 4 + k]);
    }
  }
  query_pos_rows(r0, n);
}

// qpos = clamp(query_pos_head(r), ±10).
void DfineDecoder::Impl::query_pos_rows(int64_t r0, int64_t n) const {
  const TensorView p = rows(qpos, r0, n);
  query_pos_head.forward(rows(ref, r0, n), p, serial, r0);
  for (int64_t k = 0; k < n * kHidden; ++k) {
    p[k] = std::min(std::max(p[k], -kQueryPosClamp), kQueryPosClamp);
  }
}

// Layer i after its self-attention (whose output is in `attn`), for queries [r0, r0 + n): norm1,
// cross-attention, gate, FFN, then FDR; the last layer also gives the logits, the others the
// next layer's reference and qpos.
void DfineDecoder::Impl::layer_rows(int i, int64_t r0, int64_t n, TensorView boxes,
                                    TensorView logits) const {
  const DecoderLayer& l = layers[i];
  const bool last = i == kLayers - 1;
  const TensorView tq = rows(t, r0, n), aq = rows(attn, r0, n), zq = rows(z, r0, n);
  const TensorView fq = rows(f, r0, n), cq = rows(corners, r0, n), rq = rows(ref, r0, n);
  const int64_t nd = n * kHidden;

  layer_norm(tq, aq, l.norm1, tq, serial);
  const float* pq = qpos.data() + r0 * kHidden;
  for (int64_t k = 0; k < nd; ++k) zq[k] = tq[k] + pq[k];
  const TensorView sq = rows(samp, r0, n);
  linear(zq, l.sampling, Act::kNone, sq, serial);   // [n, 288]
  deform_attn(memory, rq, sq, deform, aq, serial);  // ca [n, 128]

  const TensorView cat = rows(tc, r0, n), g = rows(gamma, r0, n);
  for (int64_t q = 0; q < n; ++q) {
    std::copy(tq.row(q), tq.row(q) + kHidden, cat.row(q));
    std::copy(aq.row(q), aq.row(q) + kHidden, cat.row(q) + kHidden);
  }
  linear(cat, l.gate, Act::kSigmoid, g, serial);  // [n, 256]
  for (int64_t q = 0; q < n; ++q) {
    const float* gr = g.row(q);
    const float* tr = tq.row(q);
    const float* ar = aq.row(q);
    float* out = fq.row(q);
    for (int64_t k = 0; k < kHidden; ++k) out[k] = gr[k] * tr[k] + gr[kHidden + k] * ar[k];
  }
  layer_norm(fq, ConstTensorView(), l.gate_norm, tq, serial);

  const TensorView hq = rows(ffn, r0, n);
  linear(tq, l.linear1, act, hq, serial);         // [n, 512]
  linear(hq, l.linear2, Act::kNone, fq, serial);  // [n, 128]
  layer_norm(tq, fq, l.norm3, tq, serial, kFfnClamp);

  if (i == 0) {
    const TensorView ri = rows(r_init, r0, n);
    pre_bbox_head.forward(tq, ri, serial, r0);  // logits
    for (int64_t k = 0; k < n * 4; ++k) ri[k] = logistic(ri[k] + logit_eps(rq[k]));
    dec_bbox_head[0].forward(tq, cq, serial, r0);  // t + 0, then + 0
  } else {
    const float* tp = t_prev.data() + r0 * kHidden;
    for (int64_t k = 0; k < nd; ++k) zq[k] = tq[k] + tp[k];
    dec_bbox_head[i].forward(zq, cq, serial, r0);
    const float* cp = corners_prev.data() + r0 * kCorners;
    for (int64_t k = 0; k < n * kCorners; ++k) cq[k] += cp[k];
  }
  decode_rows(r0, n, last ? rows(boxes, r0, n) : rq);

  if (last) {
    const TensorView lq = rows(logits, r0, n);
    linear(tq, score_head, Act::kNone, lq, serial);  // [n, C]
    quality_rows(r0, n);
    const int64_t c = num_classes;
    for (int64_t q = 0; q < n; ++q) {
      for (int64_t k = 0; k < c; ++k) lq[q * c + k] += lqe_out[r0 + q];
    }
    return;
  }
  std::copy(tq.data(), tq.data() + nd, t_prev.data() + r0 * kHidden);
  std::copy(cq.data(), cq.data() + n * kCorners, corners_prev.data() + r0 * kCorners);
  query_pos_rows(r0, n);  // for layer i + 1, from the new reference
}

// p_e = softmax(corners[33e : 33e + 33]) (spec §2.6.3 step 4), then
// box = distance2bbox(r_init, Σ_n p_e[n]·W(n), c) (step 5), in PyTorch's order.
void DfineDecoder::Impl::decode_rows(int64_t r0, int64_t n, TensorView box) const {
  for (int64_t seg = r0 * 4; seg < (r0 + n) * 4; ++seg) {
    const Eigen::Map<const Eigen::ArrayXf> cs(corners.data() + seg * kBins, kBins);
    Eigen::Map<Eigen::ArrayXf> p(probs.data() + seg * kBins, kBins);
    p = (cs - cs.maxCoeff()).exp();
    p *= 1.0f / p.sum();
  }
  const float c = reg_scale;
  for (int64_t q = 0; q < n; ++q) {
    float d[4];
    for (int e = 0; e < 4; ++e) {
      const float* p = probs.data() + (r0 + q) * kCorners + e * kBins;
      float acc = 0.0f;
      for (int64_t k = 0; k < kBins; ++k) acc += p[k] * project[k];
      d[e] = acc;
    }
    const float* r = r_init.data() + (r0 + q) * 4;
    const float x1 = r[0] - (0.5f * c + d[0]) * (r[2] / c);
    const float y1 = r[1] - (0.5f * c + d[1]) * (r[3] / c);
    const float x2 = r[0] + (0.5f * c + d[2]) * (r[2] / c);
    const float y2 = r[1] + (0.5f * c + d[3]) * (r[3] / c);
    float* b = box.row(q);
    b[0] = (x1 + x2) / 2.0f;
    b[1] = (y1 + y2) / 2.0f;
    b[2] = x2 - x1;
    b[3] = y2 - y1;
  }
}

// LQE: per edge the top-4 bin probabilities (descending) and their mean, edge-major -> MLP.
void DfineDecoder::Impl::quality_rows(int64_t r0, int64_t n) const {
  for (int64_t q = r0; q < r0 + n; ++q) {
    for (int e = 0; e < 4; ++e) {
      float p[kBins];
      std::memcpy(p, probs.data() + q * kCorners + e * kBins, sizeof(p));
      std::partial_sort(p, p + kLqeTopK, p + kBins, [](float a, float b) { return a > b; });
      float* s = lqe_in.data() + q * kLqeIn + e * (kLqeTopK + 1);
      float sum = 0.0f;
      for (int k = 0; k < kLqeTopK; ++k) {
        s[k] = p[k];
        sum += p[k];
      }
      s[kLqeTopK] = sum / float(kLqeTopK);
    }
  }
  lqe.forward(rows(lqe_in, r0, n), rows(lqe_out, r0, n), serial, r0);
}

DfineDecoder::DfineDecoder() : impl_(std::make_unique<Impl>()) {}
DfineDecoder::~DfineDecoder() = default;
DfineDecoder::DfineDecoder(DfineDecoder&&) noexcept = default;
DfineDecoder& DfineDecoder::operator=(DfineDecoder&&) noexcept = default;

void DfineDecoder::load(const Weights& w, Act activation) {
  Impl& m = *impl_;
  m.act = activation;
  const std::vector<int64_t> score_shape = w.shape_of("dec_score_head.2.weight");
  if (score_shape.size() != 2 || score_shape[1] != kHidden || score_shape[0] < 1) {
    throw Error(w.key("dec_score_head.2.weight"),
                "expected [C, 128], found rank " + std::to_string(score_shape.size()));
  }
  const int64_t c = score_shape[0];
  m.num_classes = c;

  // Constants (spec §2.6, §2.8): reg_scale may be int64 or float32; Weights::scalar converts.
  const float up = std::fabs(w.scalar("up"));
  m.reg_scale = std::fabs(w.scalar("reg_scale"));
  if (!(m.reg_scale > 0.0f)) throw Error(w.key("reg_scale"), "must be non-zero");
  // W(n) with the reference's float32 operations (weighting_function).
  const float a1 = up * m.reg_scale, a2 = a1 * 2.0f;
  const float step = std::pow(a1 + 1.0f, float(2.0 / double(kRegMax - 2)));
  const int64_t half = kRegMax / 2;
  m.project[0] = -a2;
  for (int64_t i = half - 1, k = 1; i >= 1; --i, ++k)
    m.project[k] = -std::pow(step, float(i)) + 1.0f;
  m.project[half] = 0.0f;
  for (int64_t i = 1; i < half; ++i) m.project[half + i] = std::pow(step, float(i)) - 1.0f;
  m.project[kRegMax] = a2;

  m.enc_proj = load_linear(w, "enc_output.proj", kHidden, kHidden);
  m.enc_norm = load_layer_norm(w, "enc_output.norm", kHidden);
  m.enc_score = load_linear(w, "enc_score_head", kHidden, c);
  m.enc_bbox_head.load(w, "enc_bbox_head", kHidden, kHidden, 4, 3, activation);
  m.query_pos_head.load(w, "query_pos_head", 4, 2 * kHidden, kHidden, 2, activation);
  m.pre_bbox_head.load(w, "pre_bbox_head", kHidden, kHidden, 4, 3, activation);
  for (int i = 0; i < kLayers; ++i) {
    m.dec_bbox_head[i].load(w, "dec_bbox_head." + std::to_string(i), kHidden, kHidden, kCorners, 3,
                            activation);
  }
  m.score_head = load_linear(w, "dec_score_head.2", kHidden, c);
  m.lqe.load(w, "decoder.lqe_layers.2.reg_conf", kLqeIn, kLqeHidden, 1, 2, activation);

  const int64_t points = kLevels * kPointsPerLevel;
  for (int i = 0; i < kLayers; ++i) {
    const std::string p = "decoder.layers." + std::to_string(i) + ".";
    DecoderLayer& l = m.layers[i];
    l.self_attn = MultiheadAttention(load_mha(w, p + "self_attn", kHidden, kHeads));
    l.norm1 = load_layer_norm(w, p + "norm1", kHidden);
    const Weights wf = w.with_precision(Precision::kFloat32);  // stacked before packing
    l.sampling = stack_linear(
        load_linear(wf, p + "cross_attn.sampling_offsets", kHidden, kHeads * points * 2),
        load_linear(wf, p + "cross_attn.attention_weights", kHidden, kHeads * points),
        w.precision());
    // The per-point offset scale is 1/P_l by construction; the kernel computes it, so check the
    // stored buffer agrees rather than trusting either silently.
    const Tensor nps = w.get(p + "cross_attn.num_points_scale", {points});
    for (int64_t k = 0; k < points; ++k) {
      if (std::fabs(nps[k] - 1.0f / float(kPointsPerLevel)) > 1e-6f) {
        throw Error(w.key(p + "cross_attn.num_points_scale"),
                    "expected 1/" + std::to_string(kPointsPerLevel) + " for every point");
      }
    }
    l.gate = load_linear(w, p + "gateway.gate", 2 * kHidden, 2 * kHidden);
    l.gate_norm = load_layer_norm(w, p + "gateway.norm", kHidden);
    l.linear1 = load_linear(w, p + "linear1", kHidden, kFeedforward);
    l.linear2 = load_linear(w, p + "linear2", kFeedforward, kHidden);
    l.norm3 = load_layer_norm(w, p + "norm3", kHidden);
  }
}

int64_t DfineDecoder::num_classes() const { return impl_->num_classes; }
int64_t DfineDecoder::num_queries() const { return impl_->queries; }

void DfineDecoder::prepare(int64_t h4, int64_t w4, int64_t h5, int64_t w5) {
  Impl& m = *impl_;
  if (m.num_classes == 0) throw Error("decoder", "prepare() before load()");
  if (h4 <= 0 || w4 <= 0 || h5 <= 0 || w5 <= 0) {
    throw Error("decoder", "empty level " + std::to_string(h4) + "x" + std::to_string(w4) + " / " +
                               std::to_string(h5) + "x" + std::to_string(w5));
  }
  m.h4 = h4, m.w4 = w4, m.h5 = h5, m.w5 = w5;
  const int64_t n4 = h4 * w4, n5 = h5 * w5, t = n4 + n5;
  const int64_t q = std::min(kMaxQueries, t);
  const int64_t c = m.num_classes;
  m.tokens = t;
  m.queries = q;

  m.deform.heads = kHeads;
  m.deform.offset_scale = 0.5f;
  m.deform.num_levels = kLevels;
  m.deform.levels[0] = {h4, w4, 0, kPointsPerLevel};
  m.deform.levels[1] = {h5, w5, n4, kPointsPerLevel};

  // Anchors (spec §2.6.1 step 2) in the reference's float32 operations.
  m.anchor_logit.reshape(Shape{t, 4});
  m.valid.assign(t, 1);
  m.all_valid = true;
  const int64_t hs[kLevels] = {h4, h5}, ws[kLevels] = {w4, w5};
  int64_t row = 0;
  for (int l = 0; l < kLevels; ++l) {
    const float wh = float(double(kAnchorGrid) * std::pow(2.0, l));
    for (int64_t y = 0; y < hs[l]; ++y) {
      for (int64_t x = 0; x < ws[l]; ++x, ++row) {
        const float a[4] = {(float(x) + 0.5f) / float(ws[l]), (float(y) + 0.5f) / float(hs[l]), wh,
                            wh};
        bool ok = true;
        for (float v : a) ok = ok && v > kAnchorEps && v < 1.0f - kAnchorEps;
        for (int k = 0; k < 4; ++k) {
          m.anchor_logit[row * 4 + k] = ok ? std::log(a[k] / (1.0f - a[k])) : INFINITY;
        }
        m.valid[row] = ok ? 1 : 0;
        m.all_valid = m.all_valid && ok;
      }
    }
  }

  m.idx.assign(q, 0);
  m.topk_scratch.assign(t, 0);
  m.memory.reshape(Shape{t, kHidden});
  m.enc_out.reshape(Shape{t, kHidden});
  m.enc_logits.reshape(Shape{t, c});
  m.enc_best.reshape(Shape{t});
  m.idx_float.reshape(Shape{q});
  for (Tensor* x : {&m.t, &m.qpos, &m.z, &m.attn, &m.f, &m.t_prev}) x->reshape(Shape{q, kHidden});
  for (Tensor* x : {&m.ref, &m.ref_logit, &m.r_init}) x->reshape(Shape{q, 4});
  m.samp.reshape(Shape{q, m.layers[0].sampling.out_features()});
  m.tc.reshape(Shape{q, 2 * kHidden});
  m.gamma.reshape(Shape{q, 2 * kHidden});
  m.ffn.reshape(Shape{q, kFeedforward});
  m.corners.reshape(Shape{q, kCorners});
  m.corners_prev.reshape(Shape{q, kCorners});
  m.probs.reshape(Shape{q, kCorners});
  m.lqe_in.reshape(Shape{q, kLqeIn});
  m.lqe_out.reshape(Shape{q, 1});
  m.enc_bbox_head.prepare(q);
  m.query_pos_head.prepare(q);
  m.pre_bbox_head.prepare(q);
  for (Mlp& h : m.dec_bbox_head) h.prepare(q);
  m.lqe.prepare(q);
  for (DecoderLayer& l : m.layers) l.self_attn.prepare(q);
}

void DfineDecoder::forward(ConstTensorView p4, ConstTensorView p5, Tensor& logits, Tensor& boxes,
                           ThreadPool& pool, Trace* trace) const {
  const Impl& m = *impl_;
  if (p4.shape() != Shape{kHidden, m.h4, m.w4} || p5.shape() != Shape{kHidden, m.h5, m.w5}) {
    throw Error("decoder", "inputs " + p4.shape().str() + ", " + p5.shape().str() +
                               " but prepared for " + Shape{kHidden, m.h4, m.w4}.str() + ", " +
                               Shape{kHidden, m.h5, m.w5}.str());
  }
  const int64_t t_count = m.tokens, q_count = m.queries, c = m.num_classes;
  const int64_t n4 = m.h4 * m.w4, n5 = m.h5 * m.w5;

  // --- Query selection (§2.6.1) ---
  transpose(p4.data(), kHidden, n4, m.memory.data(), pool);                 // [n4, 128]
  transpose(p5.data(), kHidden, n5, m.memory.data() + n4 * kHidden, pool);  // [n5, 128]
  trace_put(trace, "dec.memory", m.memory);
  pool.parallel_for(
      t_count, [&](int64_t b, int64_t e) { m.token_rows(b, e - b); }, 64);
  trace_put(trace, "dec.enc_output", m.enc_out);
  trace_put(trace, "dec.enc_logits", m.enc_logits);
  topk(m.enc_best.data(), t_count, q_count, m.idx.data(), m.topk_scratch.data());
  pool.parallel_for(
      q_count, [&](int64_t b, int64_t e) { m.selection_rows(b, e - b); }, 16);
  if (trace != nullptr) {
    for (int64_t q = 0; q < q_count; ++q) m.idx_float[q] = float(m.idx[q]);
    trace_put(trace, "dec.topk_idx", m.idx_float);
    trace_put(trace, "dec.ref0", m.ref);
    trace_put(trace, "dec.content", m.t);
  }

  // --- Decoder layers with FDR (§2.6.2, §2.6.3) ---
  logits.reshape(Shape{q_count, c});
  boxes.reshape(Shape{q_count, 4});
  for (int i = 0; i < kLayers; ++i) {
    m.layers[i].self_attn.forward(m.t, m.qpos, m.attn.view(), pool);
    pool.parallel_for(
        q_count, [&](int64_t b, int64_t e) { m.layer_rows(i, b, e - b, boxes, logits); }, 16);
    if (trace != nullptr) {
      const std::string name = "dec.layer" + std::to_string(i);
      if (i == 0) trace_put(trace, "dec.r_init", m.r_init);
      trace_put(trace, name + ".t", m.t);
      trace_put(trace, name + ".corners", m.corners);
      trace_put(trace, name + ".box", i == kLayers - 1 ? boxes.view() : m.ref.view());
    }
  }
  trace_put(trace, "dec.logits", logits);
  trace_put(trace, "dec.boxes", boxes);
}

}  // namespace jfd3
