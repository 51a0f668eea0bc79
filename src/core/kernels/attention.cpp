#include "jfd3/kernels/attention.h"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <vector>

#include "gemm_f32.h"
#include "jfd3/error.h"
#include "jfd3/kernels/neighborhood_attention.h"

namespace jfd3 {
namespace {

// Query rows per task: two of the token-form GEMM's 6-row blocks, few enough to balance threads.
constexpr int64_t kRowsPerTask = 2 * detail::kTokenRows;

// In-place soft-max of one row (exp_inplace: the polynomial exp of the neighbourhood attention).
inline void softmax_row(float* s, int64_t n) {
  Eigen::Map<Eigen::ArrayXf> a(s, n);
  a -= a.maxCoeff();
  exp_inplace(s, n);
  a *= 1.0f / a.sum();
}

// The same, scalar, for the reference.
inline void softmax_row_ref(float* s, int64_t n) {
  float m = s[0];
  for (int64_t j = 1; j < n; ++j) m = std::max(m, s[j]);
  float sum = 0.0f;
  for (int64_t j = 0; j < n; ++j) {
    s[j] = std::exp(s[j] - m);
    sum += s[j];
  }
  const float inv = 1.0f / sum;
  for (int64_t j = 0; j < n; ++j) s[j] *= inv;
}

}  // namespace

MhaWeights load_mha(const Weights& w, const std::string& name, int64_t d, int heads) {
  if (heads <= 0 || d % heads != 0) {
    throw Error(w.key(name), "d = " + std::to_string(d) + " is not divisible by " +
                                 std::to_string(heads) + " heads");
  }
  const Weights s = w.sub(name);
  // The query rows scaled by 1/√(d/heads) before slicing, so the slices (and their bf16 copies)
  // are final when made.
  Tensor in_weight = s.get("in_proj_weight", {3 * d, d}), in_bias = s.get("in_proj_bias", {3 * d});
  const float scale = 1.0f / std::sqrt(float(d / heads));
  for (int64_t i = 0; i < d * d; ++i) in_weight[i] *= scale;
  for (int64_t i = 0; i < d; ++i) in_bias[i] *= scale;
  // Float32 here: only its slices multiply, made in the model's precision.
  const LinearWeights in =
      make_linear(std::move(in_weight), std::move(in_bias), Precision::kFloat32);
  MhaWeights m;
  m.heads = heads;
  m.qk = slice_linear(in, 0, 2 * d, s.precision());
  m.v = slice_linear(in, 2 * d, 3 * d, s.precision());
  m.out = load_linear(s, "out_proj", d, d);
  return m;
}

void attention_ref(ConstTensorView x, ConstTensorView pos, const MhaWeights& w, TensorView y) {
  const int64_t t = x.dim(0), d = w.dim(), hd = w.head_dim();
  if (x.rank() != 2 || x.dim(1) != d || y.shape() != x.shape() ||
      (pos.data() != nullptr && pos.shape() != x.shape())) {
    throw Error("attention_ref", "x " + x.shape().str() + ", pos " + pos.shape().str() + ", y " +
                                     y.shape().str() + " for d = " + std::to_string(d));
  }
  // Test-only reference: plain vectors are fine here.
  const Tensor wqk = linear_float_weight(w.qk), wv = linear_float_weight(w.v);
  std::vector<float> q(t * d), k(t * d), v(t * d), o(t * d), s(t);
  for (int64_t i = 0; i < t; ++i) {
    for (int64_t r = 0; r < d; ++r) {
      float aq = w.qk.bias[r], ak = w.qk.bias[d + r], av = w.v.bias[r];
      for (int64_t c = 0; c < d; ++c) {
        const float xv = x[i * d + c];
        const float xp = pos.data() != nullptr ? xv + pos[i * d + c] : xv;
        aq += xp * wqk[r * d + c];  // already scaled by 1/√hd
        ak += xp * wqk[(d + r) * d + c];
        av += xv * wv[r * d + c];
      }
      q[i * d + r] = aq;
      k[i * d + r] = ak;
      v[i * d + r] = av;
    }
  }
  for (int64_t h = 0; h < w.heads; ++h) {
    for (int64_t i = 0; i < t; ++i) {
      for (int64_t j = 0; j < t; ++j) {
        float acc = 0.0f;
        for (int64_t c = h * hd; c < (h + 1) * hd; ++c) acc += q[i * d + c] * k[j * d + c];
        s[j] = acc;
      }
      softmax_row_ref(s.data(), t);
      for (int64_t c = h * hd; c < (h + 1) * hd; ++c) {
        float acc = 0.0f;
        for (int64_t j = 0; j < t; ++j) acc += s[j] * v[j * d + c];
        o[i * d + c] = acc;
      }
    }
  }
  linear_ref(ConstTensorView(o.data(), Shape{t, d}), w.out, Act::kNone, y);
}

MultiheadAttention::MultiheadAttention(MhaWeights w) : w_(std::move(w)) {
  const int64_t d = w_.dim();
  if (w_.heads <= 0 || d % w_.heads != 0 || w_.qk.out_features() != 2 * d ||
      w_.v.out_features() != d || w_.qk.in_features() != d || w_.v.in_features() != d) {
    throw Error("MultiheadAttention", "inconsistent weights for d = " + std::to_string(d));
  }
}

void MultiheadAttention::prepare(int64_t tokens) {
  const int64_t d = w_.dim();
  tokens_ = tokens;
  xp_.reshape(Shape{tokens, d});
  qk_.reshape(Shape{tokens, 2 * d});
  v_.reshape(Shape{tokens, d});
  o_.reshape(Shape{tokens, d});
  scores_.reshape(Shape{tokens, tokens});
  const int64_t hd = w_.head_dim();
  keys_.reshape(Shape{w_.heads, detail::packed_transposed_floats(tokens, hd)});
  values_.reshape(Shape{w_.heads, detail::packed_transposed_floats(hd, tokens)});
  zeros_.reshape(Shape{std::max(tokens, hd)});
  std::fill(zeros_.data(), zeros_.data() + zeros_.numel(), 0.0f);
}

void MultiheadAttention::forward(ConstTensorView x, ConstTensorView pos, TensorView y,
                                 ThreadPool& pool) const {
  const int64_t t = tokens_, d = w_.dim(), hd = w_.head_dim();
  if (x.shape() != Shape{t, d} || y.shape() != x.shape() ||
      (pos.data() != nullptr && pos.shape() != x.shape())) {
    throw Error("MultiheadAttention", "x " + x.shape().str() + ", pos " + pos.shape().str() +
                                          ", y " + y.shape().str() + " but prepared for " +
                                          Shape{t, d}.str());
  }
  ConstTensorView qk_in = x;
  if (pos.data() != nullptr) {
    float* xp = xp_.data();
    for (int64_t i = 0; i < t * d; ++i) xp[i] = x[i] + pos[i];
    qk_in = xp_.view();
  }
  linear(qk_in, w_.qk, Act::kNone, qk_.view(), pool);
  linear(x, w_.v, Act::kNone, v_.view(), pool);

  // Each head's keys and values packed once for the token-form GEMM (its column side): scores
  // S = Q·Kᵀ have the keys as outputs, O = S·V the head's channels. Eigen's GEMM here repacked
  // them for every block of query rows (the whole attention, 300 tokens, d = 128, 8 heads: 1.70
  // → 1.61 ms at 1 thread, 0.92 → 0.86 ms at 2, best of 300 calls, builds alternated).
  const int64_t key_floats = keys_.dim(1), value_floats = values_.dim(1);
  pool.parallel_for(w_.heads, [&](int64_t h0, int64_t h1) {
    for (int64_t h = h0; h < h1; ++h) {
      detail::pack_f32_transposed_to(qk_.data() + d + h * hd, 2 * d, 1, t, hd,
                                     keys_.data() + h * key_floats);
      detail::pack_f32_transposed_to(v_.data() + h * hd, 1, d, hd, t,
                                     values_.data() + h * value_floats);
    }
  });
  const int64_t blocks = (t + kRowsPerTask - 1) / kRowsPerTask;
  pool.parallel_for(blocks, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      const int64_t r0 = b * kRowsPerTask, n = std::min(t, r0 + kRowsPerTask) - r0;
      float* s = scores_.data() + r0 * t;
      for (int h = 0; h < w_.heads; ++h) {
        detail::gemm_f32_rows(keys_.data() + h * key_floats, t, hd,
                              qk_.data() + r0 * 2 * d + h * hd, 2 * d, n, zeros_.data(), s, t);
        for (int64_t i = 0; i < n; ++i) softmax_row(s + i * t, t);
        detail::gemm_f32_rows(values_.data() + h * value_floats, hd, t, s, t, n, zeros_.data(),
                              o_.data() + r0 * d + h * hd, d);
      }
    }
  });
  linear(o_.view(), w_.out, Act::kNone, y, pool);
}

}  // namespace jfd3
