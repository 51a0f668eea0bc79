// The D-FINE hybrid encoder for N (jfd3_spec.md §2.5). Weights under "encoder.".
//
//   C4 [512,h4,w4], C5 [1024,h5,w5] (h4 = H/16, h5 = H/32) -> P4 [128,h4,w4], P5 [128,h5,w5]
// AIFI on S5 with the (row, column) sine-cosine position embedding of spec §2.5.2, computed per
// size in prepare(). RepConv (VGGBlock) branches merged and every conv+BN folded at load.
// Trace names: "enc.S4", "enc.S5", "enc.aifi", "enc.P4", "enc.P5".
#pragma once

#include <memory>

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/trace.h"
#include "jfd3/weights.h"

namespace jfd3 {

class HybridEncoder {
 public:
  HybridEncoder();
  ~HybridEncoder();
  HybridEncoder(HybridEncoder&&) noexcept;
  HybridEncoder& operator=(HybridEncoder&&) noexcept;

  void load(const Weights& w);  // w.prefix() == "encoder."
  void prepare(int64_t h4, int64_t w4, int64_t h5, int64_t w5);
  void forward(ConstTensorView c4, ConstTensorView c5, Tensor& p4, Tensor& p5, ThreadPool& pool,
               Trace* trace = nullptr) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace jfd3
