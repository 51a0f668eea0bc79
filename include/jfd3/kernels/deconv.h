// 2-D transposed convolution (nn.ConvTranspose2d) over [C, H, W] maps, bias and activation fused.
//
// Weights are stored as PyTorch does: [C_in, C_out/g, kh, kw] (spec §0). Each input pixel scatters
// a kh×kw stamp into the output:
//   y[o, i·s_h − pad_h + a, j·s_w − pad_w + b] += Σ_{c ∈ group(o)} x[c, i, j] · W[c, o_g, a, b]
// positions outside the output are dropped; then y = epi(y + bias[o]).
// Output size: H_out = (H − 1)·s_h − 2·pad_h + kh + output_pad_h (same for W).
// MIMO-UNet's feat_extract.3/.4 are k=4, s=2, pad=1 (output exactly 2× the input, spec §2.0);
// SCA's deconv is k=4, s=4, pad=0 (non-overlapping 4×4 blocks, spec §2.3.2).
//
// Deconv2d gathers instead of scattering: output row r receives input rows i with
// a = r + pad_h − i·s_h ∈ [0, kh), so every (output channel, output row) is one independent task
// that owns its row (no write conflicts between threads, no atomics). Within the row, output
// columns are split into their s_w phases (q ≡ φ mod s_w); each phase is a plain correlation with
// the taps b ≡ φ + pad_w (mod s_w), accumulated contiguously in a phase-major scratch row, and
// the fused epilogue interleaves the phases back into the output. The k=4, s=2, pad=1 case has
// its own register-blocked loop (each output column pair reads three input columns per input
// row; deconv.cpp). deconv2d_ref is the scatter loop of the formula, kept compiled for tests.
#pragma once

#include <cstdint>

#include "jfd3/kernels/activation.h"
#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/weights.h"

namespace jfd3 {

struct Deconv2dParams {
  int stride_h = 1, stride_w = 1;
  int pad_h = 0, pad_w = 0;                // nn.ConvTranspose2d `padding`
  int output_pad_h = 0, output_pad_w = 0;  // nn.ConvTranspose2d `output_padding`
  int groups = 1;

  static Deconv2dParams make(int stride, int pad, int groups = 1) {
    Deconv2dParams p;
    p.stride_h = p.stride_w = stride;
    p.pad_h = p.pad_w = pad;
    p.groups = groups;
    return p;
  }
};

// The reference loop. x [Cin, H, W], w.weight [Cin, Cout/g, kh, kw], w.bias [Cout], y preshaped.
void deconv2d_ref(ConstTensorView x, const ConvWeights& w, const Deconv2dParams& p,
                  const Epilogue& epi, TensorView y);

class Deconv2d {
 public:
  Deconv2d() = default;
  // Takes the weights in PyTorch layout [Cin, Cout/g, kh, kw].
  Deconv2d(ConvWeights weights, Deconv2dParams params, Epilogue epilogue = {});

  Shape output_shape(const Shape& input) const;
  // Sizes the phase scratch for inputs of `input` shape.
  void prepare(const Shape& input);
  // x must have the prepared shape. y is reshaped to output_shape(x) (the TensorView form writes
  // into a preshaped view, e.g. a channel slice of a concatenation buffer). Allocates nothing.
  void forward(ConstTensorView x, Tensor& y, ThreadPool& pool) const;
  void forward(ConstTensorView x, TensorView y, ThreadPool& pool) const;

  int64_t in_channels() const { return cin_; }
  int64_t out_channels() const { return cout_; }
  const Deconv2dParams& params() const { return p_; }
  const Epilogue& epilogue() const { return epi_; }

 private:
  int64_t cin_ = 0, cout_ = 0, kh_ = 0, kw_ = 0;
  Tensor wt_;  // [Cout, Cin/g, kh, kw]: the weights regrouped per output channel for the gather
  Tensor bias_;
  Deconv2dParams p_;
  Epilogue epi_;
  Shape prepared_;
  bool upsample2_ = false;  // k=4, s=2, pad=1, groups 1: the register-blocked loop
};

}  // namespace jfd3
