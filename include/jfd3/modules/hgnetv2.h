// HGNetv2-B0 with learnable affine blocks (jfd3_spec.md §2.2, §2.4). Weights under "backbone.".
//
// The backbone is split where FSGM enters (spec §2.3): the stem, then (optionally) the guidance,
// then the four stages.
//   HgnetStem:   D [3,H,W] -> [16,H/4,W/4]                       trace "backbone.stem"
//   HgnetStages: [16,H/4,W/4] -> C4 [512,H/16,W/16], C5 [1024,H/32,W/32]
//                trace "backbone.stage0", "backbone.stage1", "backbone.C4", "backbone.C5"
// Every ConvBNAct is folded into one conv with bias at load; ReLU and LAB run in its epilogue.
#pragma once

#include <memory>

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/trace.h"
#include "jfd3/weights.h"
#include "jfd3/workspace.h"

namespace jfd3 {

class HgnetStem {
 public:
  HgnetStem();
  ~HgnetStem();
  HgnetStem(HgnetStem&&) noexcept;
  HgnetStem& operator=(HgnetStem&&) noexcept;

  void load(const Weights& w);                                  // w.prefix() == "backbone.stem."
  void prepare(int64_t h, int64_t w, Workspace* ws = nullptr);  // input size (H, W multiples of 32)
  void forward(ConstTensorView x, Tensor& out, ThreadPool& pool, Trace* trace = nullptr) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

class HgnetStages {
 public:
  HgnetStages();
  ~HgnetStages();
  HgnetStages(HgnetStages&&) noexcept;
  HgnetStages& operator=(HgnetStages&&) noexcept;

  void load(const Weights& w);  // w.prefix() == "backbone."
  // Size of the stage-0 input (H/4, W/4); scratch in ws when given (workspace.h).
  void prepare(int64_t h4, int64_t w4, Workspace* ws = nullptr);
  void forward(ConstTensorView x, Tensor& c4, Tensor& c5, ThreadPool& pool,
               Trace* trace = nullptr) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace jfd3
