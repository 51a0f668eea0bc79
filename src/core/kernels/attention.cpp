#include "jfd3/kernels/attention.h"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <vector>

#include "jfd3/error.h"
#include "jfd3/kernels/neighborhood_attention.h"

namespace jfd3 {
namespace {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using ConstStrided = Eigen::Map<const RowMatrix, 0, Eigen::OuterStride<>>;
using Strided = Eigen::Map<RowMatrix, 0, Eigen::OuterStride<>>;

// Query rows per GEMM block: enough to amortise a GEMM call per head, few enough to balance threads
// and to keep Eigen's packing buffers on the stack.
constexpr int64_t kRowsPerTask = 16;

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

  // Blocks of kRowsPerTask query rows; a block's GEMMs pack at most 16·T floats, which stays on
  // Eigen's stack path (no heap allocation) up to T = 2048.
  const int64_t blocks = (t + kRowsPerTask - 1) / kRowsPerTask;
  pool.parallel_for(blocks, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      const int64_t r0 = b * kRowsPerTask, n = std::min(t, r0 + kRowsPerTask) - r0;
      Strided S(scores_.data() + r0 * t, n, t, Eigen::OuterStride<>(t));
      for (int h = 0; h < w_.heads; ++h) {
        ConstStrided Q(qk_.data() + r0 * 2 * d + h * hd, n, hd, Eigen::OuterStride<>(2 * d));
        ConstStrided K(qk_.data() + d + h * hd, t, hd, Eigen::OuterStride<>(2 * d));
        ConstStrided V(v_.data() + h * hd, t, hd, Eigen::OuterStride<>(d));
        Strided O(o_.data() + r0 * d + h * hd, n, hd, Eigen::OuterStride<>(d));
        S.noalias() = Q * K.transpose();
        for (int64_t i = 0; i < n; ++i) softmax_row(&S(i, 0), t);
        O.noalias() = S * V;
      }
    }
  });
  linear(o_.view(), w_.out, Act::kNone, y, pool);
}

}  // namespace jfd3
