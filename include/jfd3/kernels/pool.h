// 2-D max pooling over [C, H, W] maps on an explicitly zero-padded view (spec §2.0, §2.2).
//
// HGNetv2's stem pools `F.pad(x, (0, 1, 0, 1))` with MaxPool2d(k=2, s=1, ceil_mode=True): the
// padding here is that F.pad, so the padded zeros are ordinary values that take part in the max
// (unlike MaxPool2d's own −∞ padding). On the padded map of size Hp = H + pad_top + pad_bottom:
//   y[c, i, j] = max over a, b ∈ [0, k) with (i·s + a, j·s + b) inside the padded map of
//                xp[c, i·s + a, j·s + b],   xp = x shifted by (pad_top, pad_left), 0 outside x.
// Output size: floor((Hp − k)/s) + 1, or with ceil_mode ceil((Hp − k)/s) + 1 less one if the last
// window would start past the padded map (PyTorch's rule); windows hanging over the end are
// clipped. For the stem (k=2, s=1, pad right/bottom 1) the output size equals the unpadded size.
#pragma once

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"

namespace jfd3 {

struct MaxPool2dParams {
  int kernel = 2, stride = 1;
  int pad_top = 0, pad_left = 0, pad_bottom = 0, pad_right = 0;  // zero padding (F.pad)
  bool ceil_mode = false;
};

Shape maxpool2d_output_shape(const Shape& input, const MaxPool2dParams& p);

// y preshaped to maxpool2d_output_shape (a channel slice of a concatenation buffer is fine).
void maxpool2d(ConstTensorView x, const MaxPool2dParams& p, TensorView y, ThreadPool& pool);

// The reference loop of the formula above.
void maxpool2d_ref(ConstTensorView x, const MaxPool2dParams& p, TensorView y);

}  // namespace jfd3
