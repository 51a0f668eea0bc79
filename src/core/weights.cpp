#include "jfd3/weights.h"

#include <cmath>

#include "jfd3/error.h"
#include "kernels/gemm_bf16.h"

namespace jfd3 {

Tensor Weights::get(const std::string& name, const std::vector<int64_t>& shape) const {
  const std::vector<float> values = file_->read_float(key(name), shape);
  return Tensor(Shape(shape), values);
}

std::vector<int64_t> Weights::shape_of(const std::string& name) const {
  const TensorRecord* t = file_->find(key(name));
  if (t == nullptr) throw Error(file_->origin() + ": tensor '" + key(name) + "'", "missing");
  return t->shape;
}

float Weights::scalar(const std::string& name) const {
  const TensorRecord* t = file_->find(key(name));
  if (t == nullptr) throw Error(file_->origin() + ": tensor '" + key(name) + "'", "missing");
  if (t->numel() != 1) {
    throw Error(file_->origin() + ": tensor '" + key(name) + "'",
                "has shape " + t->shape_string() + ", expected a scalar ([] or [1])");
  }
  return file_->to_float(*t)[0];
}

void fold_batchnorm(const Weights& bn, ConvWeights* conv) {
  const int64_t cout = conv->weight.dim(0);
  const std::vector<int64_t> c{cout};
  const Tensor gamma = bn.get("weight", c), beta = bn.get("bias", c);
  const Tensor mean = bn.get("running_mean", c), var = bn.get("running_var", c);
  const int64_t per_out = conv->weight.numel() / cout;
  for (int64_t o = 0; o < cout; ++o) {
    if (!(var[o] >= 0.0f)) {
      throw Error(bn.key("running_var"),
                  "negative or NaN variance at channel " + std::to_string(o));
    }
    const float s = gamma[o] / std::sqrt(var[o] + kBatchNormEps);
    float* w = conv->weight.data() + o * per_out;
    for (int64_t i = 0; i < per_out; ++i) w[i] *= s;
    conv->bias[o] = beta[o] + (conv->bias[o] - mean[o]) * s;
  }
}

const char* precision_name(Precision p) { return p == Precision::kBfloat16 ? "bf16" : "fp32"; }

bool parse_precision(const std::string& name, Precision* p) {
  if (name == "fp32") {
    *p = Precision::kFloat32;
  } else if (name == "bf16") {
    *p = Precision::kBfloat16;
  } else {
    return false;
  }
  return true;
}

bool precision_supported(Precision p) { return p == Precision::kFloat32 || detail::cpu_has_bf16(); }

std::string precision_unsupported_reason(Precision p) {
  if (precision_supported(p)) return "";
  return std::string("precision ") + precision_name(p) +
         " needs a CPU with AVX512-BF16, and this one has none";
}

ConvWeights load_conv(const Weights& w, const std::string& conv_name,
                      const std::vector<int64_t>& shape, const std::string& bn_name) {
  ConvWeights out;
  out.precision = w.precision();
  const Weights conv = w.sub(conv_name);
  out.weight = conv.get("weight", shape);
  if (conv.has("bias")) {
    out.bias = conv.get("bias", {shape[0]});
  } else {
    out.bias = Tensor(Shape{shape[0]});
    out.bias.fill(0.0f);
  }
  if (!bn_name.empty()) fold_batchnorm(w.sub(bn_name), &out);
  return out;
}

}  // namespace jfd3
