// 2-D convolution over [C, H, W] maps, with BN/bias/activation/LAB fused into the output pass.
//
// y[o, i, j] = epi( bias[o] + Σ_{c ∈ group(o), a, b} W[o, c, a, b] ·
//                   x[c, i·s_h − pad_top + a·d, j·s_w − pad_left + b·d] ),  zero padding.
// Output size: H_out = (H + pad_top + pad_bottom − d·(kh − 1) − 1) / s_h + 1 (same for W).
// Asymmetric padding expresses HGNetv2's "pad right/bottom by one" (spec §2.2).
//
// Conv2d is a prepared operator (load → prepare(shape) → forward): it picks its algorithm once
// (depthwise loop; direct loop for tiny channel counts; 1×1 as a plain GEMM; im2col + GEMM
// otherwise). im2col runs one column tile at a time in the thread pool's per-thread scratch
// (ThreadPool::scratch), so a conv holds no per-size buffer and forward() allocates nothing once
// the pool's scratch has grown on the first frame. The two GEMM algorithms keep only their packed
// weights: float32 for src/core/kernels/gemm_f32.h, or with weights of Precision::kBfloat16 the
// bf16 kernel's (src/core/kernels/gemm_bf16.h); the direct loops stay float32. conv2d_ref is the
// plain loop of the formula above, kept compiled for tests.
#pragma once

#include <cstdint>
#include <memory>
#include <vector>

#include "jfd3/kernels/activation.h"
#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/weights.h"

namespace jfd3 {
namespace detail {
struct Bf16Matrix;
struct F32Matrix;
}  // namespace detail

struct Conv2dParams {
  int stride_h = 1, stride_w = 1;
  int pad_top = 0, pad_left = 0, pad_bottom = 0, pad_right = 0;
  int dilation = 1;
  int groups = 1;

  // Symmetric "pad k//2"-style padding.
  static Conv2dParams same(int pad, int stride = 1, int groups = 1, int dilation = 1) {
    Conv2dParams p;
    p.stride_h = p.stride_w = stride;
    p.pad_top = p.pad_left = p.pad_bottom = p.pad_right = pad;
    p.groups = groups;
    p.dilation = dilation;
    return p;
  }
};

// The reference loop. x [Cin, H, W], weight [Cout, Cin/g, kh, kw], bias [Cout], y preshaped.
void conv2d_ref(ConstTensorView x, const ConvWeights& w, const Conv2dParams& p, const Epilogue& epi,
                TensorView y);

class Conv2d {
 public:
  enum class Algo { kDepthwise, kDirect, kGemm1x1, kIm2colGemm };

  Conv2d() = default;
  Conv2d(ConvWeights weights, Conv2dParams params, Epilogue epilogue = {});

  Shape output_shape(const Shape& input) const;
  // Chooses the algorithm and sizes scratch for inputs of `input` shape.
  void prepare(const Shape& input);
  // x must have the prepared shape; y is reshaped to output_shape (no allocation once prepared).
  void forward(ConstTensorView x, Tensor& y, ThreadPool& pool) const;
  void forward(ConstTensorView x, TensorView y, ThreadPool& pool) const;
  // y = forward(x) + residual (a residual block's skip), residual of y's shape, not aliasing y.
  // The direct kernel adds it in its output pass, so the sum costs no extra pass over the map;
  // the other algorithms add it afterwards. Same rounding as forward() then add_inplace().
  void forward_add(ConstTensorView x, ConstTensorView residual, TensorView y,
                   ThreadPool& pool) const;

  int64_t out_channels() const { return weight_shape_[0]; }
  Algo algo() const { return algo_; }
  // Whether forward() runs the bf16 GEMM (bf16 weights and a GEMM algorithm, once prepared).
  bool runs_bf16() const { return bf16_ != nullptr; }
  // The float32 weight is empty once prepare() has packed a GEMM's copy (the direct loops keep it).
  const ConvWeights& weights() const { return w_; }
  const Conv2dParams& params() const { return p_; }
  const Epilogue& epilogue() const { return epi_; }
  Epilogue& epilogue() { return epi_; }

 private:
  ConvWeights w_;
  Shape weight_shape_;  // w_.weight's, kept when a GEMM releases the float32 copy
  Conv2dParams p_;
  Epilogue epi_;
  Algo algo_ = Algo::kIm2colGemm;
  Shape prepared_;
  bool fast_direct_ = false;  // kDirect/kDepthwise at stride 1 or 2: the register-blocked kernel
  Tensor packed_;             // its weights (detail::pack_direct_weights)
  // The GEMM algorithms' packed weights, float32 (one per group) or bf16; shared by copies.
  std::shared_ptr<const std::vector<detail::F32Matrix>> f32_;
  std::shared_ptr<const detail::Bf16Matrix> bf16_;
};

}  // namespace jfd3
