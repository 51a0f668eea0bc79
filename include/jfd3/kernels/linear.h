// Fully connected layer over token tables (nn.Linear, jfd3_spec.md §0), activation fused:
//
//   y[t, o] = act( b[o] + Σ_i x[t, i] · W[o, i] ),   x [T, in], W [out, in], b [out], y [T, out].
//
// linear() runs the float32 GEMM's token-major form per block of tokens (the pool splits T; the
// weights packed once by make_linear, src/core/kernels/gemm_f32.h), its accumulators starting
// from the bias, and applies the activation to the block while it is still in cache. With weights
// of Precision::kBfloat16 (and a depth of at least kMinBf16Depth) it runs the bf16 kernel instead
// (src/core/kernels/gemm_bf16.h, token-major form). linear_ref is the plain loop of the formula,
// kept compiled for tests. Neither allocates.
#pragma once

#include <cstdint>
#include <memory>
#include <string>

#include "jfd3/kernels/activation.h"
#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/weights.h"

namespace jfd3 {
namespace detail {
struct Bf16Matrix;
struct F32Matrix;
}  // namespace detail

// Layers with fewer inputs stay float32 in bf16 models: the box and LQE heads' first layers
// (4 and 20 inputs), where rounding the inputs costs accuracy and the MACs are negligible.
constexpr int64_t kMinBf16Depth = 32;

struct LinearWeights {
  Tensor weight;  // [out, in] until make_linear packs it (then empty: the packed copy is kept)
  Tensor bias;    // [out]
  Precision precision = Precision::kFloat32;
  // The packed weight that linear() multiplies with: float32, or bf16 where precision asks for it
  // and the depth allows. Packed by make_linear, so weights are made only through the functions
  // below; linear_float_weight gives the float32 matrix back.
  std::shared_ptr<const detail::F32Matrix> f32;
  std::shared_ptr<const detail::Bf16Matrix> bf16;

  int64_t in_features() const;
  int64_t out_features() const;
};

// weight [out, in], bias [out]: packs the weight for linear() and releases the unpacked one, as
// bf16 when `precision` asks for it and the depth allows (throws on a CPU without AVX512-BF16),
// else float32.
LinearWeights make_linear(Tensor weight, Tensor bias, Precision precision);

// The float32 weight [out, in] (unpacked again: load time and the reference loops). Throws for a
// bf16 linear, whose float32 weight is gone.
Tensor linear_float_weight(const LinearWeights& w);

// Reads `<name>.weight` [out, in] and `<name>.bias` [out], in w's precision.
LinearWeights load_linear(const Weights& w, const std::string& name, int64_t in, int64_t out);

// Rows [begin, end) of a float32 linear (e.g. one of the q / k / v blocks of in_proj), made in
// `precision`. Throws for a bf16 linear (slice before packing).
LinearWeights slice_linear(const LinearWeights& w, int64_t begin, int64_t end, Precision precision);

// Two float32 linears over the same input as one, made in `precision`: output columns of `a`
// first, then those of `b`. Throws, as slice_linear, for bf16 ones.
LinearWeights stack_linear(const LinearWeights& a, const LinearWeights& b, Precision precision);

// The reference loop. x [T, in], y [T, out] preshaped; y must not alias x.
void linear_ref(ConstTensorView x, const LinearWeights& w, Act act, TensorView y);

// The fast path; same contract.
void linear(ConstTensorView x, const LinearWeights& w, Act act, TensorView y, ThreadPool& pool);

}  // namespace jfd3
