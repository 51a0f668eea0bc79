// Fully connected layer over token tables (nn.Linear, jfd3_spec.md §0), activation fused:
//
//   y[t, o] = act( b[o] + Σ_i x[t, i] · W[o, i] ),   x [T, in], W [out, in], b [out], y [T, out].
//
// linear() runs single-threaded Eigen GEMMs per block of tokens (the pool splits T), tiled so that
// Eigen packs its operands on the stack, and applies bias + activation to the block while it is
// still in cache. linear_ref is the plain loop of the formula, kept compiled for tests. Neither
// allocates.
#pragma once

#include <cstdint>
#include <string>

#include "jfd3/kernels/activation.h"
#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/weights.h"

namespace jfd3 {

struct LinearWeights {
  Tensor weight;  // [out, in]
  Tensor bias;    // [out]

  int64_t in_features() const { return weight.dim(1); }
  int64_t out_features() const { return weight.dim(0); }
};

// Reads `<name>.weight` [out, in] and `<name>.bias` [out].
LinearWeights load_linear(const Weights& w, const std::string& name, int64_t in, int64_t out);

// Rows [begin, end) of a linear (e.g. one of the q / k / v blocks of in_proj).
LinearWeights slice_linear(const LinearWeights& w, int64_t begin, int64_t end);

// Two linears over the same input as one: output columns of `a` first, then those of `b`.
LinearWeights stack_linear(const LinearWeights& a, const LinearWeights& b);

// The reference loop. x [T, in], y [T, out] preshaped; y must not alias x.
void linear_ref(ConstTensorView x, const LinearWeights& w, Act act, TensorView y);

// The fast path; same contract.
void linear(ConstTensorView x, const LinearWeights& w, Act act, TensorView y, ThreadPool& pool);

}  // namespace jfd3
