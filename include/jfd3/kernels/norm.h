// LayerNorm over the last (channel) dimension of a token table (nn.LayerNorm, jfd3_spec.md §0),
// with the residual add and clamp of a post-norm transformer sub-layer fused in:
//
//   v = clamp(x + residual, −clamp, +clamp)                      x, residual, y [T, D]
//   y = (v − mean(v)) / √(var(v) + eps) · weight + bias          biased variance, eps = 1e-5
//
// `residual` may be empty (a default ConstTensorView) for a plain LayerNorm; `clamp` defaults to
// +∞ (no clamp; the D-FINE FFN uses ±65504). y may alias x or residual: each row is reduced
// before it is written. Mean and variance accumulate in double (two passes over a row of D).
#pragma once

#include <cstdint>
#include <limits>
#include <string>

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/weights.h"

namespace jfd3 {

constexpr float kLayerNormEps = 1e-5f;  // every nn.LayerNorm on the inference path (spec §0)

struct LayerNormWeights {
  Tensor weight;  // [D]
  Tensor bias;    // [D]
};

// Reads `<name>.weight` and `<name>.bias`, both [d].
LayerNormWeights load_layer_norm(const Weights& w, const std::string& name, int64_t d);

// The reference loop.
void layer_norm_ref(ConstTensorView x, ConstTensorView residual, const LayerNormWeights& w,
                    TensorView y, float clamp = std::numeric_limits<float>::infinity());

// The fast path (rows split over the pool); same contract.
void layer_norm(ConstTensorView x, ConstTensorView residual, const LayerNormWeights& w,
                TensorView y, ThreadPool& pool,
                float clamp = std::numeric_limits<float>::infinity());

}  // namespace jfd3
