// FDD: the feature-domain deblurring net, MIMO-UNet with base channel 2 and 2 res blocks
// (jfd3_spec.md §2.1). Weights under "deblur.".
//
//   x [3,H,W] (H, W multiples of 4) -> F5 [3,H,W] restored image (fed to the backbone),
//                                      F3 [3,H/4,W/4] structure prior (fed to FSGM).
// Only the blurred pass runs at inference; ConvsOut.1 (F4) is skipped. Trace names:
// "fdd.F0", "fdd.F1", "fdd.F2", "fdd.F3", "fdd.F5".
#pragma once

#include <memory>

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/trace.h"
#include "jfd3/weights.h"
#include "jfd3/workspace.h"

namespace jfd3 {

class Fdd {
 public:
  Fdd();
  ~Fdd();
  Fdd(Fdd&&) noexcept;
  Fdd& operator=(Fdd&&) noexcept;

  void load(const Weights& w);  // w.prefix() == "deblur."
  // Sizes every scratch map (in ws when given, see workspace.h); forward() then allocates nothing.
  void prepare(int64_t h, int64_t w, Workspace* ws = nullptr);
  void forward(ConstTensorView x, Tensor& f5, Tensor& f3, ThreadPool& pool,
               Trace* trace = nullptr) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace jfd3
