// Element-wise tensor arithmetic over equal-sized views, split over the pool (the residual adds
// of the MIMO-UNet and the HGNetv2 blocks, FAM's gate).
#pragma once

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"

namespace jfd3 {

// y += x.
void add_inplace(TensorView y, ConstTensorView x, ThreadPool& pool);

// y = a ⊙ b.
void multiply(ConstTensorView a, ConstTensorView b, TensorView y, ThreadPool& pool);

}  // namespace jfd3
