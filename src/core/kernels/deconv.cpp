#include "jfd3/kernels/deconv.h"

#include <algorithm>

#include "conv_direct.h"
#include "jfd3/error.h"
#include "vec8.h"

namespace jfd3 {
namespace {

int64_t out_size(int64_t n, int stride, int pad, int64_t k, int output_pad) {
  return (n - 1) * stride - 2 * pad + k + output_pad;
}

// --- The k=4, s=2, pad=1 case (MIMO-UNet's feat_extract.3/.4), output [Cout, 2H, 2W] ---
// Output row 2m takes input rows m (tap a = 1) and m − 1 (a = 3); row 2m + 1 takes rows m + 1
// (a = 0) and m (a = 2). Columns likewise, so output columns 2n and 2n + 1 read input columns
// n − 1, n and n + 1 only:
//   even[n] = Σ_c Σ_(i,a) W[a][1]·x[i][n] + W[a][3]·x[i][n − 1]
//   odd[n]  = Σ_c Σ_(i,a) W[a][0]·x[i][n + 1] + W[a][2]·x[i][n]
// The fast path keeps eight n of up to kUp2Block output channels in registers and interleaves
// even and odd on the store; the general gather below would stream a scratch row per tap.
constexpr int kUp2Block = 4;

using detail::load8;
using detail::store8;
using detail::V8;

struct Up2Rows {
  int64_t i[2];  // input rows feeding the output row, with their taps a; n = how many are inside
  int a[2];
  int n = 0;
};

Up2Rows up2_rows(int64_t r, int64_t h) {
  const int64_t m = r / 2;
  const int64_t rows[2] = {r % 2 == 0 ? m : m + 1, r % 2 == 0 ? m - 1 : m};
  const int taps[2] = {r % 2 == 0 ? 1 : 0, r % 2 == 0 ? 3 : 2};
  Up2Rows out;
  for (int k = 0; k < 2; ++k) {
    if (rows[k] < 0 || rows[k] >= h) continue;
    out.i[out.n] = rows[k];
    out.a[out.n++] = taps[k];
  }
  return out;
}

// Output columns 2n and 2n + 1 of B channels, any n (bounds checked): the borders.
template <int B>
void up2_pixel(const float* x, const float* const* wk, int64_t cin, int64_t h, int64_t w,
               const Up2Rows& rows, int64_t n, float* const* out) {
  for (int o = 0; o < B; ++o) {
    float even = 0.0f, odd = 0.0f;
    for (int64_t c = 0; c < cin; ++c) {
      for (int k = 0; k < rows.n; ++k) {
        const float* xr = x + (c * h + rows.i[k]) * w;
        const float* t = wk[o] + (c * 4 + rows.a[k]) * 4;
        even += t[1] * xr[n];
        if (n >= 1) even += t[3] * xr[n - 1];
        if (n + 1 < w) odd += t[0] * xr[n + 1];
        odd += t[2] * xr[n];
      }
    }
    out[o][2 * n] = even;
    out[o][2 * n + 1] = odd;
  }
}

// Output columns [2n, 2n + 16) of B channels; needs 1 ≤ n and n + 8 < w.
template <int B>
void up2_vector(const float* x, const float* const* wk, int64_t cin, int64_t h, int64_t w,
                const Up2Rows& rows, int64_t n, float* const* out) {
  V8 even[B], odd[B];
  for (int o = 0; o < B; ++o) even[o] = odd[o] = V8{};
  for (int64_t c = 0; c < cin; ++c) {
    for (int k = 0; k < rows.n; ++k) {
      const float* xr = x + (c * h + rows.i[k]) * w + n;
      const V8 left = load8(xr - 1), centre = load8(xr), right = load8(xr + 1);
      for (int o = 0; o < B; ++o) {
        const float* t = wk[o] + (c * 4 + rows.a[k]) * 4;
        even[o] += t[1] * centre + t[3] * left;
        odd[o] += t[0] * right + t[2] * centre;
      }
    }
  }
  for (int o = 0; o < B; ++o) {
    store8(out[o] + 2 * n, __builtin_shufflevector(even[o], odd[o], 0, 8, 1, 9, 2, 10, 3, 11));
    store8(out[o] + 2 * n + 8,
           __builtin_shufflevector(even[o], odd[o], 4, 12, 5, 13, 6, 14, 7, 15));
  }
}

template <int B>
void up2_row(const float* x, const float* const* wk, int64_t cin, int64_t h, int64_t w, int64_t r,
             float* const* out) {
  const Up2Rows rows = up2_rows(r, h);
  int64_t n = 0;
  for (; n < std::min<int64_t>(1, w); ++n) up2_pixel<B>(x, wk, cin, h, w, rows, n, out);
  for (; n + 8 < w; n += 8) up2_vector<B>(x, wk, cin, h, w, rows, n, out);
  for (; n < w; ++n) up2_pixel<B>(x, wk, cin, h, w, rows, n, out);
}

void up2_row_n(int nb, const float* x, const float* const* wk, int64_t cin, int64_t h, int64_t w,
               int64_t r, float* const* out) {
  switch (nb) {
    case 4:
      return up2_row<4>(x, wk, cin, h, w, r, out);
    case 3:
      return up2_row<3>(x, wk, cin, h, w, r, out);
    case 2:
      return up2_row<2>(x, wk, cin, h, w, r, out);
    default:
      return up2_row<1>(x, wk, cin, h, w, r, out);
  }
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
  upsample2_ = kh_ == 4 && kw_ == 4 && p_.stride_h == 2 && p_.stride_w == 2 && p_.pad_h == 1 &&
               p_.pad_w == 1 && p_.output_pad_h == 0 && p_.output_pad_w == 0 && p_.groups == 1;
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
  if (upsample2_) {
    const int64_t blocks = (cout_ + kUp2Block - 1) / kUp2Block;
    // One task per (block of output channels, output row).
    pool.parallel_for(
        blocks * ho,
        [&](int64_t begin, int64_t end) {
          for (int64_t t = begin; t < end; ++t) {
            const int64_t o0 = (t / ho) * kUp2Block, r = t % ho;
            const int nb = static_cast<int>(std::min<int64_t>(kUp2Block, cout_ - o0));
            const float* wk[kUp2Block];
            float* yr[kUp2Block];
            for (int o = 0; o < nb; ++o) {
              wk[o] = wt_.data() + (o0 + o) * cin_ * 16;
              yr[o] = y.data() + ((o0 + o) * ho + r) * wo;
            }
            up2_row_n(nb, x.data(), wk, cin_, h, w, r, yr);
            // The convs' vectorised output pass, the same arithmetic as epi_() per value, whose
            // switch on the activation kept the loop scalar (the UNet's two transposed convs
            // 1.41–1.96× faster with this, 1 thread).
            for (int o = 0; o < nb; ++o) {
              detail::epilogue_row(epi_, bias_[o0 + o], yr[o], nullptr, wo);
            }
          }
        },
        4);
    return;
  }
  const int64_t cin_g = cin_ / p_.groups, cout_g = cout_ / p_.groups;
  const int64_t sh = p_.stride_h, sw = p_.stride_w;
  pool.reserve_scratch(wo);  // for every thread, before the call (thread_pool.h)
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
