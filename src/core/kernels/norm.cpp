#include "jfd3/kernels/norm.h"

#include <algorithm>
#include <cmath>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

void check(ConstTensorView x, ConstTensorView residual, const LayerNormWeights& w,
           ConstTensorView y, const char* where) {
  const bool ok = x.rank() == 2 && y.shape() == x.shape() && w.weight.numel() == x.dim(1) &&
                  w.bias.numel() == x.dim(1) &&
                  (residual.data() == nullptr || residual.shape() == x.shape());
  if (!ok) {
    throw Error(where, "x " + x.shape().str() + ", residual " + residual.shape().str() + ", y " +
                           y.shape().str() + ", weight " + w.weight.shape().str());
  }
}

inline float clamp_abs(float v, float c) { return std::min(std::max(v, -c), c); }

// One row. Reads all of x/residual before writing y, so y may alias either.
inline void norm_row(const float* x, const float* r, const float* gamma, const float* beta,
                     int64_t d, float clamp, float* y) {
  double sum = 0.0;
  for (int64_t i = 0; i < d; ++i) {
    const float v = clamp_abs(r ? x[i] + r[i] : x[i], clamp);
    sum += v;
  }
  const double mean = sum / double(d);
  double sq = 0.0;
  for (int64_t i = 0; i < d; ++i) {
    const double v = double(clamp_abs(r ? x[i] + r[i] : x[i], clamp)) - mean;
    sq += v * v;
  }
  const float rstd = float(1.0 / std::sqrt(sq / double(d) + double(kLayerNormEps)));
  const float m = float(mean);
  for (int64_t i = 0; i < d; ++i) {
    const float v = clamp_abs(r ? x[i] + r[i] : x[i], clamp);
    y[i] = (v - m) * rstd * gamma[i] + beta[i];
  }
}

}  // namespace

LayerNormWeights load_layer_norm(const Weights& w, const std::string& name, int64_t d) {
  LayerNormWeights n;
  const Weights s = w.sub(name);
  n.weight = s.get("weight", {d});
  n.bias = s.get("bias", {d});
  return n;
}

void layer_norm_ref(ConstTensorView x, ConstTensorView residual, const LayerNormWeights& w,
                    TensorView y, float clamp) {
  check(x, residual, w, y, "layer_norm_ref");
  const int64_t tokens = x.dim(0), d = x.dim(1);
  for (int64_t t = 0; t < tokens; ++t) {
    // Plain formula, in double throughout.
    double v[1024];
    if (d > 1024) throw Error("layer_norm_ref", "rows wider than 1024 are not supported");
    double mean = 0.0;
    for (int64_t i = 0; i < d; ++i) {
      float s = x[t * d + i];
      if (residual.data() != nullptr) s += residual[t * d + i];
      v[i] = clamp_abs(s, clamp);
      mean += v[i];
    }
    mean /= double(d);
    double var = 0.0;
    for (int64_t i = 0; i < d; ++i) var += (v[i] - mean) * (v[i] - mean);
    var /= double(d);
    for (int64_t i = 0; i < d; ++i) {
      y[t * d + i] =
          float((v[i] - mean) / std::sqrt(var + double(kLayerNormEps)) * double(w.weight[i]) +
                double(w.bias[i]));
    }
  }
}

void layer_norm(ConstTensorView x, ConstTensorView residual, const LayerNormWeights& w,
                TensorView y, ThreadPool& pool, float clamp) {
  check(x, residual, w, y, "layer_norm");
  const int64_t d = x.dim(1);
  const float* r = residual.data();
  pool.parallel_for(
      x.dim(0),
      [&](int64_t begin, int64_t end) {
        for (int64_t t = begin; t < end; ++t) {
          norm_row(x.data() + t * d, r ? r + t * d : nullptr, w.weight.data(), w.bias.data(), d,
                   clamp, y.data() + t * d);
        }
      },
      64);
}

}  // namespace jfd3
