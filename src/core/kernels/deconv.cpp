#include "jfd3/kernels/deconv.h"

#include <algorithm>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

int64_t out_size(int64_t n, int stride, int pad, int64_t k, int output_pad) {
  return (n - 1) * stride - 2 * pad + k + output_pad;
}

}  // namespace

void deconv2d_ref(ConstTensorView x, const ConvWeights& w, const Deconv2dParams& p,
                  const Epilogue& epi, TensorView y) {
  const int64_t cin = x.dim(0), h = x.dim(1), wd = x.dim(2);
  const int64_t cout_g = w.weight.dim(1), kh = w.weight.dim(2), kw = w.weight.dim(3);
  const int64_t cin_g = cin / p.groups, cout = cout_g * p.groups;
  const int64_t ho = y.dim(1), wo = y.dim(2);
  std::fill(y.data(), y.data() + cout * ho * wo, 0.0f);
  for (int64_t c = 0; c < cin; ++c) {
    const int64_t grp = c / cin_g;
    for (int64_t i = 0; i < h; ++i) {
      for (int64_t j = 0; j < wd; ++j) {
        const float v = x[(c * h + i) * wd + j];
        for (int64_t og = 0; og < cout_g; ++og) {
          const int64_t o = grp * cout_g + og;
          for (int64_t a = 0; a < kh; ++a) {
            for (int64_t b = 0; b < kw; ++b) {
              const int64_t r = i * p.stride_h - p.pad_h + a;
              const int64_t q = j * p.stride_w - p.pad_w + b;
              if (r < 0 || r >= ho || q < 0 || q >= wo) continue;
              y[(o * ho + r) * wo + q] += v * w.weight[((c * cout_g + og) * kh + a) * kw + b];
            }
          }
        }
      }
    }
  }
  for (int64_t o = 0; o < cout; ++o) {
    float* yo = y.data() + o * ho * wo;
    for (int64_t k = 0; k < ho * wo; ++k) yo[k] = epi(yo[k] + w.bias[o]);
  }
}

Deconv2d::Deconv2d(ConvWeights weights, Deconv2dParams params, Epilogue epilogue)
    : p_(params), epi_(epilogue) {
  const Tensor& w = weights.weight;
  if (w.rank() != 4 || p_.groups < 1 || w.dim(0) % p_.groups != 0 ||
      weights.bias.numel() != w.dim(1) * p_.groups || p_.stride_h < 1 || p_.stride_w < 1 ||
      p_.pad_h < 0 || p_.pad_w < 0 || p_.output_pad_h < 0 || p_.output_pad_w < 0) {
    throw Error("Deconv2d", "inconsistent weights " + w.shape().str() + " / params");
  }
  cin_ = w.dim(0);
  cout_ = w.dim(1) * p_.groups;
  kh_ = w.dim(2);
  kw_ = w.dim(3);
  const int64_t cin_g = cin_ / p_.groups, cout_g = cout_ / p_.groups;
  // [Cin, Cout/g, kh, kw] -> [Cout, Cin/g, kh, kw], so one output channel's taps are contiguous.
  wt_.reshape(Shape{cout_, cin_g, kh_, kw_});
  for (int64_t c = 0; c < cin_; ++c) {
    const int64_t grp = c / cin_g, cg = c % cin_g;
    for (int64_t og = 0; og < cout_g; ++og) {
      const float* src = w.data() + (c * cout_g + og) * kh_ * kw_;
      float* dst = wt_.data() + ((grp * cout_g + og) * cin_g + cg) * kh_ * kw_;
      std::copy(src, src + kh_ * kw_, dst);
    }
  }
  bias_ = std::move(weights.bias);
}

Shape Deconv2d::output_shape(const Shape& in) const {
  if (in.rank != 3 || in[0] != cin_) {
    throw Error("Deconv2d", "input " + in.str() + " does not match " + std::to_string(cin_) +
                                " input channels");
  }
  const int64_t ho = out_size(in[1], p_.stride_h, p_.pad_h, kh_, p_.output_pad_h);
  const int64_t wo = out_size(in[2], p_.stride_w, p_.pad_w, kw_, p_.output_pad_w);
  if (ho <= 0 || wo <= 0) throw Error("Deconv2d", "input " + in.str() + " is too small");
  return Shape{cout_, ho, wo};
}

void Deconv2d::prepare(const Shape& in) {
  output_shape(in);  // validates the input against the weights
  prepared_ = in;
}

void Deconv2d::forward(ConstTensorView x, Tensor& y, ThreadPool& pool) const {
  y.reshape(output_shape(x.shape()));
  forward(x, y.view(), pool);
}

void Deconv2d::forward(ConstTensorView x, TensorView y, ThreadPool& pool) const {
  if (x.shape() != prepared_) {
    throw Error("Deconv2d", "input " + x.shape().str() + " but prepared for " + prepared_.str());
  }
  const Shape out = output_shape(x.shape());
  if (y.shape() != out) {
    throw Error("Deconv2d", "output view " + y.shape().str() + ", expected " + out.str());
  }
  const int64_t h = x.dim(1), w = x.dim(2), ho = out[1], wo = out[2];
  const int64_t cin_g = cin_ / p_.groups, cout_g = cout_ / p_.groups;
  const int64_t sh = p_.stride_h, sw = p_.stride_w;
  pool.parallel_for_chunks(
      cout_ * ho,
      [&](int chunk, int64_t begin, int64_t end) {
        // One output row's phases at a time, in the thread's scratch (no per-size buffer).
        float* acc = pool.scratch(chunk, wo);  // phase φ's columns at acc[start(φ) ...]
        for (int64_t t = begin; t < end; ++t) {
          const int64_t o = t / ho, r = t % ho, grp = o / cout_g;
          std::fill(acc, acc + wo, 0.0f);
          for (int64_t a = 0; a < kh_; ++a) {
            // Input row i contributes to output row r through tap a iff r = i·s − pad + a.
            const int64_t num = r + p_.pad_h - a;
            if (num < 0 || num % sh != 0 || num / sh >= h) continue;
            const int64_t i = num / sh;
            for (int64_t cg = 0; cg < cin_g; ++cg) {
              const float* xr = x.data() + ((grp * cin_g + cg) * h + i) * w;
              const float* wk = wt_.data() + ((o * cin_g + cg) * kh_ + a) * kw_;
              float* acc_phase = acc;
              for (int64_t phase = 0; phase < sw; ++phase) {
                // Output columns q = phase + s·m, m < n; tap b reads input column m + d with
                // d = (phase + pad − b) / s (exact: b ≡ phase + pad mod s).
                const int64_t n = (wo - phase + sw - 1) / sw;
                for (int64_t b = (phase + p_.pad_w) % sw; b < kw_; b += sw) {
                  const int64_t d = (phase + p_.pad_w - b) / sw;
                  const int64_t m0 = std::max<int64_t>(0, -d), m1 = std::min<int64_t>(n, w - d);
                  const float wv = wk[b];
                  for (int64_t m = m0; m < m1; ++m) acc_phase[m] += wv * xr[m + d];
                }
                acc_phase += n;
              }
            }
          }
          // Epilogue, interleaving the phases back: column q = phase + s·m.
          float* yr = y.data() + (o * ho + r) * wo;
          const float bo = bias_[o];
          const float* acc_phase = acc;
          for (int64_t phase = 0; phase < sw; ++phase) {
            const int64_t n = (wo - phase + sw - 1) / sw;
            for (int64_t m = 0; m < n; ++m) yr[phase + m * sw] = epi_(acc_phase[m] + bo);
            acc_phase += n;
          }
        }
      },
      4);
}

}  // namespace jfd3
