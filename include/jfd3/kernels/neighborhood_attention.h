// Neighbourhood attention, NATTEN `na2d_av` semantics with relative position bias (jfd3_spec.md
// §2.0), fused with the soft-max over the window, for odd window sizes K (FSGM uses 5 and 7):
//
//   NS = (K − 1)/2,  si = clamp(i − NS, 0, H − K),  sj = clamp(j − NS, 0, W − K)
//       (windows are shifted inwards at the borders, never padded; needs H, W ≥ K)
//   tap t = a·K + b  <->  key/value position (si + a, sj + b)
//   bias[g, i, j, t] = rpb[g, (K−1) + (si+a) − i, (K−1) + (sj+b) − j]       rpb [G, 2K−1, 2K−1]
//   p[g, i, j, :]    = softmax_t(logits[g, i, j, t] + bias[g, i, j, t])
//   out[g·D + d, i, j] = Σ_t p[g, i, j, t] · value[g·D + d, si + a, sj + b]
//
// Values and outputs are [G·D, H, W] maps (group g owns D consecutive channels). The fast path
// (FSGM's, na2d_row_affine) works on one query row at a time along contiguous query columns; in
// the interior sj = j − NS, so each tap reads a contiguous value row too. The bias of query
// (i, j) is the K×K block of rpb whose top-left is (K−1 + si − i, K−1 + sj − j): the per-size
// tables are just the window starts.
#pragma once

#include <cstdint>
#include <vector>

#include "jfd3/tensor.h"

namespace jfd3 {

// The window geometry of one kernel size on one map size.
struct NaWindows {
  int kernel_size = 0;
  int64_t height = 0, width = 0;
  std::vector<int32_t> row_start;                // si for every query row i      [H]
  std::vector<int32_t> col_start;                // sj for every query column j   [W]
  int64_t interior_begin = 0, interior_end = 0;  // columns with sj = j − NS

  // Throws jfd3::Error unless K is odd and h, w >= K.
  void prepare(int kernel_size, int64_t h, int64_t w);
};

// The reference loop of the formula above. logits [G, H, W, K·K] (NATTEN layout),
// rpb [G, 2K−1, 2K−1], value [G·D, H, W], out preshaped [G·D, H, W].
void na2d_ref(ConstTensorView logits, ConstTensorView rpb, ConstTensorView value, int kernel_size,
              TensorView out);

// The fast path, for logits affine in two values per query as FSGM's factored weight_proj makes
// them: logit[t, j] = base[t] + u0[j]·c0[t] + u1[j]·c1[t] (then the bias), query row i of one
// group, D = 2 value channels. u0, u1: the row's W values; base, c0, c1: K·K values per tap;
// rpb: this group's [2K−1, 2K−1] table; value, out: the group's 2 planes of H·W floats (row i of
// out written). K ≤ 7; no allocation. The logits never exist as a [K·K, W] map: each block of 16
// interior columns keeps them in a K·K × 16 stack buffer, its soft-max and weighted sums in
// registers, and divides by Σ once at the end (na2d_ref divides the probabilities: the results
// agree to float rounding); border columns, with their own window starts and bias, go one at a
// time. The version it replaced made that map, then ran the bias, soft-max and weighted sum over
// it: stem + FSGM were 1.20× slower at 1 thread, 1.12× at 2 (512×640).
constexpr int kMaxNaTaps = 49;  // K·K for K ≤ 7
void na2d_row_affine(const NaWindows& win, const float* rpb, int64_t i, const float* u0,
                     const float* u1, const float* base, const float* c0, const float* c1,
                     const float* value, float* out);

// exp(x) in place, x clamped to [−87, 88]: the vectorisable exp of the soft-max above (≤ 1e-7
// relative error), also used by FSGM's sigmoid gates.
void exp_inplace(float* x, int64_t n);

}  // namespace jfd3
