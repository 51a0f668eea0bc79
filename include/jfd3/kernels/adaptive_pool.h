// AdaptiveAvgPool2d (jfd3_spec.md §2.0): [C, H, W] -> [C, o, o], a plain mean over each bin.
//
//   bin i of n inputs -> o outputs covers [floor(i·n/o), ceil((i+1)·n/o))
//   y[c, i, j] = mean_{r ∈ bin_i(H), s ∈ bin_j(W)} x[c, r, s]
// Bins of neighbours overlap by one when o does not divide n (H = 160, o = 7: [0,23), [22,46),
// ...). FSGM pools its key map to 7×7 (weight_key.0).
#pragma once

#include <cstdint>
#include <vector>

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"

namespace jfd3 {

struct PoolBin {
  int64_t begin = 0, end = 0;  // half-open input range
};

// The o bins over n inputs.
std::vector<PoolBin> adaptive_pool_bins(int64_t n, int64_t o);

// The reference loop, bins computed inline. x [C, H, W], y preshaped [C, o, o].
void adaptive_avg_pool2d_ref(ConstTensorView x, int64_t o, TensorView y);

class AdaptiveAvgPool2d {
 public:
  AdaptiveAvgPool2d() = default;
  explicit AdaptiveAvgPool2d(int64_t output_size) : o_(output_size) {}

  // Builds the bin tables for [C, h, w] inputs (h, w >= output size).
  void prepare(const Shape& input);
  // x as prepared, y preshaped [C, o, o]. No allocation.
  void forward(ConstTensorView x, TensorView y, ThreadPool& pool) const;

  int64_t output_size() const { return o_; }
  const std::vector<PoolBin>& row_bins() const { return rows_; }
  const std::vector<PoolBin>& col_bins() const { return cols_; }

 private:
  int64_t o_ = 7;
  Shape prepared_;
  std::vector<PoolBin> rows_, cols_;
};

}  // namespace jfd3
