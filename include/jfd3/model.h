// The JFD3 inference graph (jfd3_spec.md §1.1) composed from its modules, as one prepared object.
//
//   x [3,H,W] (RGB, [0,1], H and W multiples of 32)
//     arch "jfd3-n":     F5, F3 = fdd(x);  s = stem(F5);  g = fsgm(s, F3);  C4, C5 = stages(g)
//     arch "jfd3-n-fdd": F5 = fdd(x);      C4, C5 = stages(stem(F5))
//     arch "deim-n":     C4, C5 = stages(stem(x))
//   P4, P5 = encoder(C4, C5);  logits [Q,C], boxes [Q,4] = decoder(P4, P5)
//
// Jfd3Model::load reads a jfd3 safetensors file (include/jfd3/safetensors.h) and its metadata,
// checks every tensor the graph needs (name, shape) and folds/merges everything of spec §3.
// prepare(h, w) builds every per-size table and scratch buffer; forward() then allocates nothing.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "jfd3/kernels/activation.h"
#include "jfd3/tensor.h"
#include "jfd3/thread_pool.h"
#include "jfd3/trace.h"
#include "jfd3/weights.h"

namespace jfd3 {

// What the model file's metadata says (DESIGN.md "Weights").
struct ModelInfo {
  std::string path;
  std::string arch;  // "jfd3-n" | "jfd3-n-fdd" | "deim-n"
  int64_t num_classes = 0;
  std::vector<std::string> class_names;  // num_classes entries
  int64_t input_h = 640, input_w = 640;  // the size it was trained at
  Act activation = Act::kSiLU;
  std::string hpf_mode = "hard";
  std::string trained_on;
  int64_t num_parameters = 0;  // tensors of the file, all elements
};

// Wall time of each stage of one frame [ms] (DESIGN.md "Timing").
struct StageTimes {
  double preprocess = 0, fdd = 0, stem_fsgm = 0, backbone = 0, encoder = 0, decoder = 0,
         postprocess = 0;
  double total() const {
    return preprocess + fdd + stem_fsgm + backbone + encoder + decoder + postprocess;
  }
};

class Jfd3Model {
 public:
  // Throws jfd3::Error naming the file and the first problem (missing file, truncated, wrong
  // format or architecture, a missing or mis-shaped tensor, NaN weights).
  // `precision`: of the conv and linear GEMMs (weights.h); kBfloat16 throws without AVX512-BF16.
  static Jfd3Model load(const std::string& path, Precision precision = Precision::kFloat32);

  Jfd3Model();
  ~Jfd3Model();
  Jfd3Model(Jfd3Model&&) noexcept;
  Jfd3Model& operator=(Jfd3Model&&) noexcept;

  const ModelInfo& info() const;
  void prepare(int64_t h, int64_t w);
  int64_t prepared_h() const;
  int64_t prepared_w() const;
  int64_t num_queries() const;  // for the prepared size

  // x [3,H,W] as prepared. Fills logits() [Q,C] and boxes() [Q,4]; adds the stage times
  // (fdd, stem_fsgm, backbone, encoder, decoder) to `times` when given.
  void forward(ConstTensorView x, ThreadPool& pool, StageTimes* times = nullptr,
               Trace* trace = nullptr);
  const Tensor& logits() const;
  const Tensor& boxes() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace jfd3
