// Named access to a model file's tensors, with the checks and the load-time folds the modules use.
//
// A Weights object is a SafetensorsFile plus a key prefix ("backbone.stages.0."), so a module
// reads its parameters by the spec's local names: w.get("conv.weight", {16, 3, 3, 3}). Every
// read is checked (name, shape); errors name the full key. The folds of jfd3_spec.md §3 happen
// here, once at load, so the frame loop runs the deploy form.
#pragma once

#include <string>
#include <vector>

#include "jfd3/safetensors.h"
#include "jfd3/tensor.h"

namespace jfd3 {

constexpr float kBatchNormEps = 1e-5f;  // every nn.BatchNorm2d of the model (spec §0)

// How Conv2d and Linear multiply in their GEMMs (the 1×1 and im2col convs and the transformer
// layers, ~90 % of the model's MACs). kBfloat16 rounds their weights and inputs to bfloat16 and
// sums in float32 (CPUs with AVX512-BF16 only); every other op stays float32. A property of the
// loaded weights, so that a model is built for one precision without each module passing it on.
enum class Precision { kFloat32, kBfloat16 };
const char* precision_name(Precision p);                      // "fp32", "bf16"
bool parse_precision(const std::string& name, Precision* p);  // false for an unknown name
bool precision_supported(Precision p);                        // by this CPU
// Why this CPU cannot run p ("" when it can): the one wording of every refusal.
std::string precision_unsupported_reason(Precision p);

class Weights {
 public:
  Weights(const SafetensorsFile& file, std::string prefix = "",
          Precision precision = Precision::kFloat32)
      : file_(&file), prefix_(std::move(prefix)), precision_(precision) {}

  // The weights under "<prefix><name>.".
  Weights sub(const std::string& name) const {
    return Weights(*file_, key(name) + ".", precision_);
  }
  Precision precision() const { return precision_; }
  // The same tensors read for another precision (parts combined before they are packed).
  Weights with_precision(Precision p) const { return Weights(*file_, prefix_, p); }
  std::string key(const std::string& name) const { return prefix_ + name; }
  const std::string& prefix() const { return prefix_; }
  bool has(const std::string& name) const { return file_->contains(key(name)); }

  // The tensor "<prefix><name>" as float32; it must have exactly `shape`.
  Tensor get(const std::string& name, const std::vector<int64_t>& shape) const;
  // The tensor's shape (throws if missing).
  std::vector<int64_t> shape_of(const std::string& name) const;
  // A scalar stored as [] or [1] (LAB scale/bias, HPF cutoff, decoder constants).
  float scalar(const std::string& name) const;

 private:
  const SafetensorsFile* file_;
  std::string prefix_;
  Precision precision_;
};

// A convolution's weight [Cout, Cin/g, kh, kw] and bias [Cout] after folding.
struct ConvWeights {
  Tensor weight;
  Tensor bias;  // always present after folding (zeros for a bias-free conv)
  Precision precision = Precision::kFloat32;  // of the GEMM, if Conv2d picks one (load_conv: w's)
};

// Reads conv `<conv_name>.weight` (+ `.bias` if present) and folds BatchNorm `<bn_name>`
// (weight, bias, running_mean, running_var; eps 1e-5) into it:
//   W' = W·γ/√(σ²+ε),  b' = β + (b − μ)·γ/√(σ²+ε).
// An empty bn_name reads the conv alone.
ConvWeights load_conv(const Weights& w, const std::string& conv_name,
                      const std::vector<int64_t>& shape, const std::string& bn_name = "");

// Folds BatchNorm `bn` into an already loaded conv (used for re-parameterised branches).
void fold_batchnorm(const Weights& bn, ConvWeights* conv);

}  // namespace jfd3
