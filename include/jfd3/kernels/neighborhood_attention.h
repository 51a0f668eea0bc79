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
// works on one query row at a time with tap-major logits (logits[t·stride + j]), so the bias,
// soft-max and the weighted sum all run along contiguous query columns; in the interior sj = j −
// NS, so each tap reads a contiguous value row too. The bias of query (i, j) is the K×K block of
// rpb whose top-left is (K−1 + si − i, K−1 + sj − j): the per-size tables are just the window
// starts.
#pragma once

#include <cstdint>
#include <vector>

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"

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

// Fast path for query row i of one group. logits: K·K taps of this row, tap t at
// logits + t·tap_stride, columns contiguous; overwritten with the probabilities. rpb: this group's
// [2K−1, 2K−1] table. value, out: this group's D planes of H·W floats; row i of each out plane is
// written. No allocation.
void na2d_row(const NaWindows& win, const float* rpb, int64_t i, float* logits, int64_t tap_stride,
              const float* value, int64_t d, float* out);

// A whole map with the fast path, split over (group, row). logits [G, K·K, H, W] (tap-major;
// consumed), rpb [G, 2K−1, 2K−1], value [G·D, H, W], out preshaped [G·D, H, W]. For tests and
// small maps: its tap stride H·W is often a multiple of 4 KiB, which makes the K·K tap rows of
// one query row share L1 sets (2× slower); FSGM gives na2d_row a [K·K, W] scratch per row.
void na2d(const NaWindows& win, TensorView logits, ConstTensorView rpb, ConstTensorView value,
          TensorView out, ThreadPool& pool);

// exp(x) in place, x clamped to [−87, 88]: the vectorisable exp of the soft-max above (≤ 1e-7
// relative error), also used by FSGM's sigmoid gates.
void exp_inplace(float* x, int64_t n);

}  // namespace jfd3
