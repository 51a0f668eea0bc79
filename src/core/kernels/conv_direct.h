// Conv2d's register-blocked direct kernel for stride-1 and stride-2 convolutions with few channels
// per group (the MIMO-UNet's 2–14-channel convs at full resolution and its stride-2 downsampling,
// the stem's first conv, the depthwise convs and the backbone's depthwise downsampling). Internal
// to jfd3_core: Conv2d picks it and tests compare Conv2d against conv2d_ref.
//
// Why: the simple direct loop adds one tap at a time into the output row, i.e. it loads and
// stores every output value cin·kh·kw times. Here up to four output channels × 24 pixels stay in
// registers while all taps are summed, so each input vector is loaded once per block of four
// output channels and each output value is stored once. Depthwise convs run one channel per task
// over a zero-padded copy of the channel's plane (no border columns left to special-case).
// The model's shapes (the FDD's convs, the stem's 2×2, the 3×3 stride-2 downsampling and the
// 5×5 and 7×7 depthwise convs) run variants with the kernel size and stride fixed at compile time.
#pragma once

#include <cstdint>

#include "jfd3/kernels/activation.h"
#include "jfd3/kernels/conv.h"
#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"

namespace jfd3 {
namespace detail {

// Output channels per register block.
constexpr int kDirectBlock = 4;

// Weights [Cout, Cin/g, kh, kw] re-ordered per block of kDirectBlock output channels (within a
// group) as [block][c][a][b][o in block], so the taps of one input value are adjacent.
Tensor pack_direct_weights(const Tensor& weight, int groups);

// Whether an epilogue's activation is ReLU or none: those two, LAB and a residual are applied in
// one pass as max, FMA and add (by epilogue_row, and by the float32 GEMM in its registers).
bool epilogue_in_one_pass(Act act);

// y = post_scale·act(y + bias) + post_bias [+ residual] over one output row of n floats, residual
// null or the matching residual row: the output pass of every conv path. The bias is added after
// the taps, as the reference does (starting the sum from it rounds differently, enough to move a
// box of the detector parity test by 6e-3 px). ReLU or none in one vectorised pass with LAB and
// the residual (the row is in L1; doing this in the direct kernel's registers before each store
// measured 20 % slower on the UNet's convs, at 1 thread); other activations through
// activate_inplace first, skipping the adds and the LAB pass that would change nothing.
void epilogue_row(const Epilogue& epi, float bias, float* y, const float* residual, int64_t n);

// y = epi(conv(x) + bias) [+ residual] for stride 1 or 2 (the same in both directions:
// supports_direct), any padding, dilation and groups. x [Cin, H, W], y preshaped [Cout, Ho, Wo],
// residual null or [Cout, Ho, Wo] (added to each output row after the epilogue). packed from
// pack_direct_weights.
inline bool supports_direct(const Conv2dParams& p) {
  return p.stride_h == p.stride_w && (p.stride_h == 1 || p.stride_h == 2);
}
void conv2d_direct(ConstTensorView x, const Tensor& weight, const Tensor& packed, const float* bias,
                   const Conv2dParams& p, const Epilogue& epi, TensorView y, ThreadPool& pool,
                   const float* residual = nullptr);

// Whether conv2d_direct runs one of its fixed-size kernels for this conv (x [Cin, H, W], weight
// [Cout, Cin/g, kh, kw], y [Cout, Ho, Wo]): Conv2d gives it such convs up to 16 output channels,
// which would otherwise take im2col.
bool has_fixed_kernel(const Shape& x, const Shape& weight, const Shape& y, const Conv2dParams& p);

}  // namespace detail
}  // namespace jfd3
