// Multi-head self-attention with nn.MultiheadAttention semantics (batch_first, dropout 0;
// jfd3_spec.md §2.0), as used by AIFI (§2.5.1) and the decoder self-attention (§2.6.2):
//
//   q = (x + pos)·Wqᵀ + bq,  k = (x + pos)·Wkᵀ + bk,  v = x·Wvᵀ + bv        x, pos [T, d]
//   o[:, h·hd:(h+1)·hd] = softmax(q_h·k_hᵀ / √hd) · v_h                     heads of width hd
//   y = o·W_outᵀ + b_out                                                    y [T, d]
//
// in_proj_weight [3d, d] stacks Wq, Wk, Wv (rows 0…d−1, d…2d−1, 2d…3d−1). The 1/√hd scale is
// folded into Wq and bq at load (PyTorch scales q before q·kᵀ too). MultiheadAttention is a
// prepared operator: prepare(T) sizes its scratch, forward() allocates nothing and splits query
// rows over the pool (each task runs every head over its rows). attention_ref is the plain loop.
#pragma once

#include <cstdint>
#include <string>

#include "jfd3/kernels/linear.h"
#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/weights.h"

namespace jfd3 {

struct MhaWeights {
  LinearWeights qk;   // [2d, d]: Wq (pre-scaled by 1/√hd) then Wk; both read x + pos
  LinearWeights v;    // [d, d]
  LinearWeights out;  // out_proj [d, d]
  int heads = 0;

  int64_t dim() const { return out.out_features(); }
  int64_t head_dim() const { return dim() / heads; }
};

// Reads `<name>.in_proj_weight` [3d, d], `<name>.in_proj_bias` [3d], `<name>.out_proj.*`.
MhaWeights load_mha(const Weights& w, const std::string& name, int64_t d, int heads);

// The reference loop. x [T, d], pos [T, d] or empty (then q = k = x), y [T, d] (may not alias x).
void attention_ref(ConstTensorView x, ConstTensorView pos, const MhaWeights& w, TensorView y);

class MultiheadAttention {
 public:
  MultiheadAttention() = default;
  explicit MultiheadAttention(MhaWeights w);

  void prepare(int64_t tokens);
  // x, pos as in attention_ref (pos may be empty); y [T, d] may alias x.
  void forward(ConstTensorView x, ConstTensorView pos, TensorView y, ThreadPool& pool) const;

  const MhaWeights& weights() const { return w_; }

 private:
  MhaWeights w_;
  int64_t tokens_ = 0;
  mutable Tensor xp_;      // [T, d]   x + pos
  mutable Tensor qk_;      // [T, 2d]  q (scaled) | k
  mutable Tensor v_;       // [T, d]
  mutable Tensor o_;       // [T, d]   concatenated head outputs
  mutable Tensor scores_;  // [T, T]   one row per query, reused across heads
  mutable Tensor keys_;    // [heads, ·]  each head's keys in the token GEMM's panels
  mutable Tensor values_;  // [heads, ·]  each head's values, likewise
  Tensor zeros_;           // [max(T, d/heads)]  the GEMMs' bias
};

}  // namespace jfd3
