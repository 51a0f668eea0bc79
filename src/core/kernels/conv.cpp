#include "jfd3/kernels/conv.h"

#include <Eigen/Core>
#include <algorithm>
#include <cstring>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using ConstRowMap = Eigen::Map<const RowMatrix, 0, Eigen::OuterStride<>>;
using RowMap = Eigen::Map<RowMatrix, 0, Eigen::OuterStride<>>;

// Below this many multiply-adds per output pixel a GEMM's packing costs more than it saves
// (perf_notes.md: 10–25 GFLOPS for M = 2..8 in every library), so small convs run a direct loop.
constexpr int64_t kDirectMaxMacsPerPixel = 8 * 8 * 9;

struct Geometry {
  int64_t cin, h, w, cout, kh, kw, ho, wo;
};

Geometry geometry(const Shape& in, const ConvWeights& w, const Conv2dParams& p) {
  Geometry g;
  g.cin = in[0];
  g.h = in[1];
  g.w = in[2];
  g.cout = w.weight.dim(0);
  g.kh = w.weight.dim(2);
  g.kw = w.weight.dim(3);
  g.ho = (g.h + p.pad_top + p.pad_bottom - p.dilation * (g.kh - 1) - 1) / p.stride_h + 1;
  g.wo = (g.w + p.pad_left + p.pad_right - p.dilation * (g.kw - 1) - 1) / p.stride_w + 1;
  return g;
}

// Adds w · x[c, i·s − pt + a·d, j·s − pl + b·d] over output row `i` (columns [0, wo)) into out.
inline void accumulate_row(const float* xc, const Geometry& g, const Conv2dParams& p, int64_t i,
                           int64_t a, int64_t b, float wv, float* out) {
  const int64_t r = i * p.stride_h - p.pad_top + a * p.dilation;
  if (r < 0 || r >= g.h) return;
  const float* xr = xc + r * g.w;
  const int64_t off = b * p.dilation - p.pad_left;
  // Output columns j whose input column j·s + off lies in [0, w).
  int64_t j0 = off >= 0 ? 0 : (-off + p.stride_w - 1) / p.stride_w;
  int64_t j1 = g.w - 1 - off < 0 ? 0 : std::min<int64_t>(g.wo, (g.w - 1 - off) / p.stride_w + 1);
  if (p.stride_w == 1) {
    for (int64_t j = j0; j < j1; ++j) out[j] += wv * xr[j + off];
  } else {
    for (int64_t j = j0; j < j1; ++j) out[j] += wv * xr[j * p.stride_w + off];
  }
}

void apply_epilogue(const Epilogue& epi, float bias, float* y, int64_t n) {
  if (epi.act == Act::kNone && epi.post_scale == 1.0f && epi.post_bias == 0.0f) {
    for (int64_t k = 0; k < n; ++k) y[k] += bias;
    return;
  }
  for (int64_t k = 0; k < n; ++k) y[k] = epi(y[k] + bias);
}

}  // namespace

void conv2d_ref(ConstTensorView x, const ConvWeights& w, const Conv2dParams& p,
                const Epilogue& epi, TensorView y) {
  const Geometry g = geometry(x.shape(), w, p);
  const int64_t cin_g = g.cin / p.groups, cout_g = g.cout / p.groups;
  for (int64_t o = 0; o < g.cout; ++o) {
    const int64_t grp = o / cout_g;
    for (int64_t i = 0; i < g.ho; ++i) {
      for (int64_t j = 0; j < g.wo; ++j) {
        float acc = w.bias[o];
        for (int64_t c = 0; c < cin_g; ++c) {
          for (int64_t a = 0; a < g.kh; ++a) {
            for (int64_t b = 0; b < g.kw; ++b) {
              const int64_t r = i * p.stride_h - p.pad_top + a * p.dilation;
              const int64_t s = j * p.stride_w - p.pad_left + b * p.dilation;
              if (r < 0 || r >= g.h || s < 0 || s >= g.w) continue;
              acc += w.weight[((o * cin_g + c) * g.kh + a) * g.kw + b] *
                     x[((grp * cin_g + c) * g.h + r) * g.w + s];
            }
          }
        }
        y[(o * g.ho + i) * g.wo + j] = epi(acc);
      }
    }
  }
}

Conv2d::Conv2d(ConvWeights weights, Conv2dParams params, Epilogue epilogue)
    : w_(std::move(weights)), p_(params), epi_(epilogue) {
  if (w_.weight.rank() != 4 || w_.bias.numel() != w_.weight.dim(0) || p_.groups < 1 ||
      w_.weight.dim(0) % p_.groups != 0 || p_.stride_h < 1 || p_.stride_w < 1 ||
      p_.dilation < 1) {
    throw Error("Conv2d", "inconsistent weights " + w_.weight.shape().str() + " / params");
  }
}

Shape Conv2d::output_shape(const Shape& in) const {
  if (in.rank != 3 || in[0] != w_.weight.dim(1) * p_.groups) {
    throw Error("Conv2d", "input " + in.str() + " does not match weights " +
                              w_.weight.shape().str() + " with groups " +
                              std::to_string(p_.groups));
  }
  const Geometry g = geometry(in, w_, p_);
  if (g.ho <= 0 || g.wo <= 0) throw Error("Conv2d", "input " + in.str() + " is too small");
  return Shape{g.cout, g.ho, g.wo};
}

void Conv2d::prepare(const Shape& in) {
  const Shape out = output_shape(in);
  const Geometry g = geometry(in, w_, p_);
  const int64_t cin_g = g.cin / p_.groups;
  prepared_ = in;
  if (p_.groups == g.cin && p_.groups == g.cout) {
    algo_ = Algo::kDepthwise;
  } else if (cin_g * g.kh * g.kw * (g.cout / p_.groups) <= kDirectMaxMacsPerPixel) {
    algo_ = Algo::kDirect;
  } else if (g.kh == 1 && g.kw == 1 && p_.stride_h == 1 && p_.stride_w == 1 && p_.groups == 1 &&
             p_.pad_top == 0 && p_.pad_left == 0 && p_.pad_bottom == 0 && p_.pad_right == 0) {
    algo_ = Algo::kGemm1x1;
  } else {
    algo_ = Algo::kIm2colGemm;
    col_.reshape(Shape{cin_g * g.kh * g.kw, out[1] * out[2]});
  }
}

void Conv2d::forward(ConstTensorView x, Tensor& y, ThreadPool& pool) const {
  y.reshape(output_shape(x.shape()));
  forward(x, y.view(), pool);
}

void Conv2d::forward(ConstTensorView x, TensorView y, ThreadPool& pool) const {
  if (x.shape() != prepared_) {
    throw Error("Conv2d", "input " + x.shape().str() + " but prepared for " + prepared_.str());
  }
  const Geometry g = geometry(x.shape(), w_, p_);
  const int64_t hw = g.ho * g.wo;
  const int64_t cin_g = g.cin / p_.groups, cout_g = g.cout / p_.groups;
  const float* wt = w_.weight.data();
  const float* bias = w_.bias.data();

  switch (algo_) {
    case Algo::kDepthwise:
    case Algo::kDirect: {
      // One task per (output channel, output row): accumulate every tap into the row, then the
      // epilogue. Rows are independent, so any split over threads gives the same result.
      pool.parallel_for(g.cout * g.ho, [&](int64_t begin, int64_t end) {
        for (int64_t t = begin; t < end; ++t) {
          const int64_t o = t / g.ho, i = t % g.ho, grp = o / cout_g;
          float* out = y.data() + o * hw + i * g.wo;
          std::fill(out, out + g.wo, 0.0f);
          for (int64_t c = 0; c < cin_g; ++c) {
            const float* xc = x.data() + (grp * cin_g + c) * g.h * g.w;
            const float* wk = wt + (o * cin_g + c) * g.kh * g.kw;
            for (int64_t a = 0; a < g.kh; ++a) {
              for (int64_t b = 0; b < g.kw; ++b) {
                accumulate_row(xc, g, p_, i, a, b, wk[a * g.kw + b], out);
              }
            }
          }
          apply_epilogue(epi_, bias[o], out, g.wo);
        }
      }, 4);
      return;
    }
    case Algo::kGemm1x1: {
      // Y[Cout, HW] = W[Cout, Cin] · X[Cin, HW], split over column blocks.
      pool.parallel_for(hw, [&](int64_t begin, int64_t end) {
        const int64_t n = end - begin;
        ConstRowMap W(wt, g.cout, g.cin, Eigen::OuterStride<>(g.cin));
        ConstRowMap X(x.data() + begin, g.cin, n, Eigen::OuterStride<>(hw));
        RowMap Y(y.data() + begin, g.cout, n, Eigen::OuterStride<>(hw));
        Y.noalias() = W * X;
        for (int64_t o = 0; o < g.cout; ++o) apply_epilogue(epi_, bias[o], &Y(o, 0), n);
      }, 64);
      return;
    }
    case Algo::kIm2colGemm: {
      const int64_t k = cin_g * g.kh * g.kw;
      for (int64_t grp = 0; grp < p_.groups; ++grp) {
        pool.parallel_for(hw, [&](int64_t begin, int64_t end) {
          const int64_t n = end - begin;
          // im2col of this column block: row (c, a, b), column output pixel.
          for (int64_t c = 0; c < cin_g; ++c) {
            const float* xc = x.data() + (grp * cin_g + c) * g.h * g.w;
            for (int64_t a = 0; a < g.kh; ++a) {
              for (int64_t b = 0; b < g.kw; ++b) {
                float* dst = col_.data() + ((c * g.kh + a) * g.kw + b) * hw;
                for (int64_t q = begin; q < end; ++q) {
                  const int64_t i = q / g.wo, j = q % g.wo;
                  const int64_t r = i * p_.stride_h - p_.pad_top + a * p_.dilation;
                  const int64_t s = j * p_.stride_w - p_.pad_left + b * p_.dilation;
                  dst[q] = (r >= 0 && r < g.h && s >= 0 && s < g.w) ? xc[r * g.w + s] : 0.0f;
                }
              }
            }
          }
          ConstRowMap W(wt + grp * cout_g * k, cout_g, k, Eigen::OuterStride<>(k));
          ConstRowMap X(col_.data() + begin, k, n, Eigen::OuterStride<>(hw));
          RowMap Y(y.data() + grp * cout_g * hw + begin, cout_g, n, Eigen::OuterStride<>(hw));
          Y.noalias() = W * X;
          for (int64_t o = 0; o < cout_g; ++o) {
            apply_epilogue(epi_, bias[grp * cout_g + o], &Y(o, 0), n);
          }
        }, 64);
      }
      return;
    }
  }
}

}  // namespace jfd3
