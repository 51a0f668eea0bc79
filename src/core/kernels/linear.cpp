#include "jfd3/kernels/linear.h"

#include <algorithm>
#include <cstring>

#include "gemm_bf16.h"
#include "gemm_f32.h"
#include "jfd3/error.h"

namespace jfd3 {
namespace {

// A block of tokens is worth a task of its own above this many multiply-adds; below it the
// hand-off costs more than the work (the decoder heads have out = 1 or 4).
constexpr int64_t kMinMacsPerTask = 1 << 16;

void check(ConstTensorView x, const LinearWeights& w, ConstTensorView y, const char* where) {
  if (x.rank() != 2 || y.rank() != 2 || x.dim(1) != w.in_features() ||
      y.dim(1) != w.out_features() || x.dim(0) != y.dim(0) || w.bias.numel() != w.out_features()) {
    throw Error(where, "x " + x.shape().str() + ", y " + y.shape().str() + " do not fit weight [" +
                           std::to_string(w.out_features()) + ", " +
                           std::to_string(w.in_features()) + "]");
  }
}

}  // namespace

int64_t LinearWeights::in_features() const {
  return bf16 ? bf16->depth : f32 ? f32->depth : weight.dim(1);
}
int64_t LinearWeights::out_features() const {
  return bf16 ? bf16->rows : f32 ? f32->rows : weight.dim(0);
}

LinearWeights make_linear(Tensor weight, Tensor bias, Precision precision) {
  LinearWeights l;
  l.weight = std::move(weight);
  l.bias = std::move(bias);
  l.precision = precision;
  if (l.weight.rank() != 2 || l.bias.numel() != l.weight.dim(0)) {
    throw Error("linear", "weight " + l.weight.shape().str() + " and bias " + l.bias.shape().str() +
                              " are not [out, in] and [out]");
  }
  const int64_t in = l.in_features(), out = l.out_features();
  if (precision == Precision::kBfloat16 && in >= kMinBf16Depth && in <= detail::kMaxBf16RowsDepth) {
    if (!precision_supported(precision)) {
      throw Error("linear", precision_unsupported_reason(precision));
    }
    l.bf16 = std::make_shared<const detail::Bf16Matrix>(
        detail::pack_bf16_transposed(l.weight.data(), out, in));
  } else {
    l.f32 = std::make_shared<const detail::F32Matrix>(
        detail::pack_f32_transposed(l.weight.data(), out, in));
  }
  l.weight = Tensor();  // linear() reads the packed copy only
  return l;
}

Tensor linear_float_weight(const LinearWeights& w) {
  if (w.bf16 != nullptr) {
    throw Error("linear", "the float32 weights are gone: this linear keeps only its bf16 copy");
  }
  if (w.f32 == nullptr) return w.weight;
  Tensor weight(Shape{w.out_features(), w.in_features()});
  detail::unpack_f32_transposed(*w.f32, weight.data());
  return weight;
}

LinearWeights load_linear(const Weights& w, const std::string& name, int64_t in, int64_t out) {
  const Weights s = w.sub(name);
  return make_linear(s.get("weight", {out, in}), s.get("bias", {out}), w.precision());
}

LinearWeights slice_linear(const LinearWeights& w, int64_t begin, int64_t end,
                           Precision precision) {
  const Tensor whole = linear_float_weight(w);
  if (begin < 0 || end > w.out_features() || begin >= end) {
    throw Error("slice_linear", "rows [" + std::to_string(begin) + ", " + std::to_string(end) +
                                    ") of " + whole.shape().str());
  }
  const int64_t in = w.in_features(), n = end - begin;
  Tensor weight(Shape{n, in}), bias(Shape{n});
  std::memcpy(weight.data(), whole.data() + begin * in, sizeof(float) * n * in);
  std::memcpy(bias.data(), w.bias.data() + begin, sizeof(float) * n);
  return make_linear(std::move(weight), std::move(bias), precision);
}

LinearWeights stack_linear(const LinearWeights& a, const LinearWeights& b, Precision precision) {
  const Tensor wa = linear_float_weight(a), wb = linear_float_weight(b);
  if (a.in_features() != b.in_features()) {
    throw Error("stack_linear",
                wa.shape().str() + " and " + wb.shape().str() + " read different inputs");
  }
  const int64_t in = a.in_features(), na = a.out_features(), nb = b.out_features();
  Tensor weight(Shape{na + nb, in}), bias(Shape{na + nb});
  std::memcpy(weight.data(), wa.data(), sizeof(float) * na * in);
  std::memcpy(weight.data() + na * in, wb.data(), sizeof(float) * nb * in);
  std::memcpy(bias.data(), a.bias.data(), sizeof(float) * na);
  std::memcpy(bias.data() + na, b.bias.data(), sizeof(float) * nb);
  return make_linear(std::move(weight), std::move(bias), precision);
}

void linear_ref(ConstTensorView x, const LinearWeights& w, Act act, TensorView y) {
  check(x, w, y, "linear_ref");
  const Tensor weight = linear_float_weight(w);
  const int64_t tokens = x.dim(0), in = w.in_features(), out = w.out_features();
  for (int64_t t = 0; t < tokens; ++t) {
    for (int64_t o = 0; o < out; ++o) {
      float acc = 0.0f;
      for (int64_t i = 0; i < in; ++i) acc += x[t * in + i] * weight[o * in + i];
      y[t * out + o] = activate(act, acc + w.bias[o]);
    }
  }
}

void linear(ConstTensorView x, const LinearWeights& w, Act act, TensorView y, ThreadPool& pool) {
  check(x, w, y, "linear");
  const int64_t tokens = x.dim(0), in = w.in_features(), out = w.out_features();
  const float* bias = w.bias.data();
  // Whole register blocks of tokens per piece (the pool cuts at multiples of the grain).
  const int64_t min_tokens = std::max<int64_t>(1, kMinMacsPerTask / std::max<int64_t>(1, in * out));
  const int64_t grain =
      (min_tokens + detail::kTokenRows - 1) / detail::kTokenRows * detail::kTokenRows;
  if (w.bf16 != nullptr) {
    pool.parallel_for(
        tokens,
        [&](int64_t begin, int64_t end) {
          float* yb = y.data() + begin * out;
          detail::gemm_bf16_rows(*w.bf16, x.data() + begin * in, end - begin, yb, out);
          for (int64_t t = 0; t < end - begin; ++t) {
            for (int64_t o = 0; o < out; ++o) yb[t * out + o] += bias[o];
          }
          activate_inplace(act, yb, (end - begin) * out);
        },
        grain);
    return;
  }
  if (w.f32 == nullptr) throw Error("linear", "unpacked weights: make them with make_linear");
  pool.parallel_for(
      tokens,
      [&](int64_t begin, int64_t end) {
        float* yb = y.data() + begin * out;
        detail::gemm_f32_rows(*w.f32, x.data() + begin * in, end - begin, bias, yb, out);
        activate_inplace(act, yb, (end - begin) * out);
      },
      grain);
}

}  // namespace jfd3
