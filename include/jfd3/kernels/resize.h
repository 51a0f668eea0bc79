// Nearest-neighbour resize of [C, H, W] maps by integer factors (F.interpolate, mode "nearest",
// spec §2.0): ×1/f keeps every f-th pixel, out[c, y, x] = in[c, f·y, f·x] (no averaging; odd
// sizes floor, as PyTorch does); ×f replicates each pixel into an f×f block,
// out[c, y, x] = in[c, y / f, x / f].
//
// The output is a preshaped view, so a resize can write straight into a channel slice of a
// concatenation buffer (MIMO-UNet's AFF inputs, spec §2.1). resize_nearest_ref is PyTorch's index
// rule for a scale factor s, src = min(floor(dst · (1/s)), in − 1), kept compiled for tests.
#pragma once

#include "jfd3/kernels/activation.h"
#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"

namespace jfd3 {

// y [C, H/f, W/f] (floor) = every f-th pixel of x [C, H, W].
void resize_nearest_down(ConstTensorView x, int factor, TensorView y, ThreadPool& pool);
// y [C, H·f, W·f] = x [C, H, W] with each pixel repeated into an f×f block.
void resize_nearest_up(ConstTensorView x, int factor, TensorView y, ThreadPool& pool);
// y [C, H·f, W·f] = act(y + resize_nearest_up(x, f)), without the upsampled copy: a 1×1 conv over
// a concatenation that holds upsampled maps is the sum of 1×1 convs, and a 1×1 conv commutes
// with nearest upsampling, so the upsampled part can be convolved at the low resolution and
// added here (the FDD's AFFs).
void add_nearest_up(ConstTensorView x, int factor, Act act, TensorView y, ThreadPool& pool);

// The reference: y preshaped; scale_factor as passed to F.interpolate (0.5, 2, ...).
void resize_nearest_ref(ConstTensorView x, float scale_factor, TensorView y);

}  // namespace jfd3
