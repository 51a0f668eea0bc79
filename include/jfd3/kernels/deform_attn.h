// Multi-scale deformable attention sampling of the D-FINE decoder (jfd3_spec.md §2.6.2 step 3),
// `grid_sample` form (bilinear, zero padding, align_corners = False; §2.0):
//
//   α[h, :] = softmax(logits[h, :])           one soft-max over all P points of both levels
//   ℓ[h, p] = r.xy + Δ[h, p] · (1/P_l) · r.wh · offset_scale      P_l: points on p's level l
//   px = ℓ.x·w_l − 0.5,  py = ℓ.y·h_l − 0.5                       pixel on level l
//   out[q, h·hd + c] = Σ_p α[h, p] · bilinear(M_l, px, py)[h·hd + c]    taps outside give 0
//
// The value is the memory itself (no value projection): M [T, D] is token-major, level l's pixel
// (y, x) is row start_l + y·w_l + x, and head h reads columns h·hd … h·hd + hd − 1 of that row.
// `sampling` [Q, heads·P·3] holds, per query, the offsets Δ (heads, P, 2 = x, y) followed by the
// attention logits (heads, P): the outputs of sampling_offsets and attention_weights, which the
// decoder computes as one stacked linear. Points of level 0 come first. Neither function
// allocates; deform_attn splits queries over the pool.
#pragma once

#include <cstdint>

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"

namespace jfd3 {

struct DeformAttnParams {
  static constexpr int kMaxLevels = 4;
  static constexpr int kMaxPoints = 64;  // total over levels, per head
  struct Level {
    int64_t h = 0, w = 0;  // map size
    int64_t start = 0;     // first memory row of the level
    int points = 0;        // sampling points per head on this level
  };
  int heads = 8;
  float offset_scale = 0.5f;
  int num_levels = 0;
  Level levels[kMaxLevels];

  int total_points() const;
};

// The reference loop. memory [T, D], ref [Q, 4] (cx, cy, w, h), sampling [Q, heads·P·3],
// out [Q, D] preshaped.
void deform_attn_ref(ConstTensorView memory, ConstTensorView ref, ConstTensorView sampling,
                     const DeformAttnParams& p, TensorView out);

// The fast path; same contract.
void deform_attn(ConstTensorView memory, ConstTensorView ref, ConstTensorView sampling,
                 const DeformAttnParams& p, TensorView out, ThreadPool& pool);

}  // namespace jfd3
