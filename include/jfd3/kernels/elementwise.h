// Element-wise tensor arithmetic over equal-sized views, split over the pool (the residual adds
// of the MIMO-UNet and the HGNetv2 blocks, FAM's gate), and the transpose between [C, N] maps
// and [N, C] token tables.
#pragma once

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"

namespace jfd3 {

// y += x.
void add_inplace(TensorView y, ConstTensorView x, ThreadPool& pool);

// y = a ⊙ b.
void multiply(ConstTensorView a, ConstTensorView b, TensorView y, ThreadPool& pool);

// dst[c·rows + r] = src[r·cols + c]: a [rows, cols] matrix as [cols, rows] (the encoder's and the
// decoder's map planes to token rows and back), in square tiles so that both sides are read and
// written a cache line at a time; split over the pool by tiles of dst rows. No aliasing.
void transpose(const float* src, int64_t rows, int64_t cols, float* dst, ThreadPool& pool);

}  // namespace jfd3
