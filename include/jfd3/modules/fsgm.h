// Frequency structure guidance (jfd3_spec.md §2.3): guide_proj, FSGM, guide_proj_out.
// Weights under "backbone." (guide_proj.weight, guide.*, guide_proj_out.weight).
//
//   stem [16,h,w], prior F3 [3,h,w] (h = H/4, w = W/4) -> [16,h,w] = guide_proj_out(FSGM(stem,
//   guide_proj(prior))), which replaces the stem output (no residual).
// Load-time simplifications of spec §3: LePE branches merged into one 7×7 depthwise with bias,
// CDSA's pwconv1→BN→pwconv2 as one 1×1, BN folds, the factored weight_proj, the high-pass filter
// applied to the 3-channel prior before guide_proj (they commute). The HPF mask, its passing
// row/column bands, the neighbourhood-attention windows and RPB gathers are per-size tables built
// in prepare(). Trace names: "fsgm.hf" (HPF output on 16 channels), "fsgm.key_map", "fsgm.q",
// "fsgm.k", "fsgm.attn", "fsgm.lepe", "backbone.fsgm", "backbone.guide_out".
// The filter runs the official hard mask at σ(frm.HPF.cutoff). (The HPF kernel also implements the
// metadata's "soft" mode, but Weights does not expose the file's metadata, so it is not selectable
// here yet.) forward() uses per-size scratch inside the object: one call at a time per instance.
#pragma once

#include <memory>

#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/trace.h"
#include "jfd3/weights.h"
#include "jfd3/workspace.h"

namespace jfd3 {

class Fsgm {
 public:
  Fsgm();
  ~Fsgm();
  Fsgm(Fsgm&&) noexcept;
  Fsgm& operator=(Fsgm&&) noexcept;

  void load(const Weights& w);  // w.prefix() == "backbone."
  // The FSGM map size (H/4, W/4); h, w >= 7 and % 4 == 0. Scratch in ws when given.
  void prepare(int64_t h, int64_t w, Workspace* ws = nullptr);
  void forward(ConstTensorView stem, ConstTensorView prior, Tensor& out, ThreadPool& pool,
               Trace* trace = nullptr) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace jfd3
