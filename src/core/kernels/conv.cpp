#include "jfd3/kernels/conv.h"

#include <algorithm>
#include <cstring>

#include "conv_direct.h"
#include "gemm_bf16.h"
#include "gemm_f32.h"
#include "jfd3/error.h"
#include "jfd3/kernels/elementwise.h"
#include "vec8.h"

namespace jfd3 {
namespace {

// Below this many multiply-adds per output pixel a GEMM's packing costs more than it saves
// (perf_notes.md: 10–25 GFLOPS for M = 2..8 in every library), so small convs run a direct loop.
constexpr int64_t kDirectMaxMacsPerPixel = 8 * 8 * 9;
// A 1×1 conv is a plain GEMM, efficient once both of its sides reach a SIMD width or so: FSGM's
// 16→16 runs 5× faster as a GEMM than as the direct loop; the UNet's 14→2, 8→4 stay direct.
constexpr int64_t kGemmMinChannels1x1 = 8;
// From this many output channels (per group) a k×k conv goes to im2col + GEMM however few its
// MACs: im2col gathers each input tap once for all of them (at stride 2 with a shuffle), where the
// direct kernel gathers it again for every block of four. The stem's 3→16 3×3 stride-2 conv took
// 2.3 ms direct and 1.0 ms as a GEMM, its 8→16 2×2 1.08 and 0.85 ms (2 threads, 512×640); the
// 8-channel convs (the UNet's, the stem's 16→8) gain little or lose, and stay direct.
constexpr int64_t kGemmMinOutChannels = 16;
// ... except float32 stride-1 convs the direct kernel has a fixed-size variant for
// (conv_direct.h), up to this many outputs: the backbone's first three 16→16 3×3 convs ran
// 1.20–1.26× faster direct than as im2col + float32 GEMM, the stem's 8→16 2×2 1.08–1.14× (best
// of 100 calls, 128×160 and 256×320); with 32 or 64 outputs, or at stride 2 (the stem's 3→16),
// the GEMM stays ahead. bf16 weights keep their GEMM (twice float32's rate where it runs; not
// measured against this kernel, which would make them float32 again).
constexpr int64_t kFixedDirectMaxOutChannels = 16;
// The GEMM paths' pieces of the pool are whole multiples of this many output columns: four of
// the micro-kernel's 24-column panels, so that no piece but the map's last ends in a part panel.
constexpr int64_t kColumnGrain = 4 * detail::kGemmCols;

struct Geometry {
  int64_t cin, h, w, cout, kh, kw, ho, wo;
};

// `weight`: the shape [Cout, Cin/g, kh, kw] of the conv's weight.
Geometry geometry(const Shape& in, const Shape& weight, const Conv2dParams& p) {
  Geometry g;
  g.cin = in[0];
  g.h = in[1];
  g.w = in[2];
  g.cout = weight[0];
  g.kh = weight[2];
  g.kw = weight[3];
  g.ho = (g.h + p.pad_top + p.pad_bottom - p.dilation * (g.kh - 1) - 1) / p.stride_h + 1;
  g.wo = (g.w + p.pad_left + p.pad_right - p.dilation * (g.kw - 1) - 1) / p.stride_w + 1;
  return g;
}

// Output columns [j0, j1) whose input column j·stride + off lies inside [0, w) (empty if none).
inline void columns_inside(const Geometry& g, const Conv2dParams& p, int64_t off, int64_t* j0,
                           int64_t* j1) {
  *j0 = off >= 0 ? 0 : (-off + p.stride_w - 1) / p.stride_w;
  *j1 = g.w - 1 - off < 0 ? 0 : std::min<int64_t>(g.wo, (g.w - 1 - off) / p.stride_w + 1);
  *j0 = std::min(*j0, std::max(*j1, int64_t{0}));
}

// Adds w · x[c, i·s − pt + a·d, j·s − pl + b·d] over output row `i` (columns [0, wo)) into out.
inline void accumulate_row(const float* xc, const Geometry& g, const Conv2dParams& p, int64_t i,
                           int64_t a, int64_t b, float wv, float* out) {
  const int64_t r = i * p.stride_h - p.pad_top + a * p.dilation;
  if (r < 0 || r >= g.h) return;
  const float* xr = xc + r * g.w;
  const int64_t off = b * p.dilation - p.pad_left;
  int64_t j0, j1;
  columns_inside(g, p, off, &j0, &j1);
  if (p.stride_w == 1) {
    for (int64_t j = j0; j < j1; ++j) out[j] += wv * xr[j + off];
  } else {
    for (int64_t j = j0; j < j1; ++j) out[j] += wv * xr[j * p.stride_w + off];
  }
}

// Columns per float32 GEMM call: the packed X (k × tile) fills kGemmTileFloats, whole panels.
int64_t f32_tile(int64_t k) {
  return std::max<int64_t>(1, detail::kGemmTileFloats / k / detail::kGemmCols) * detail::kGemmCols;
}

// The part of the epilogue the float32 GEMM does in its registers (ReLU or none, then LAB); what
// is left for finish_tile otherwise (the other activations, then LAB).
detail::GemmOutput gemm_output(const Epilogue& epi) {
  detail::GemmOutput out;
  if (detail::epilogue_in_one_pass(epi.act)) {
    if (epi.act == Act::kReLU) out.floor = 0.0f;
    out.scale = epi.post_scale;
    out.shift = epi.post_bias;
  }
  return out;
}

// Y's rows [0, m) × n columns of one GEMM call (row stride y_stride): the rest of its epilogue
// while they are in cache.
void finish_tile(const Epilogue& epi, int64_t m, float* y, int64_t y_stride, int64_t n) {
  if (detail::epilogue_in_one_pass(epi.act)) return;
  for (int64_t o = 0; o < m; ++o) detail::epilogue_row(epi, 0.0f, y + o * y_stride, nullptr, n);
}

// The bf16 kernel's column tiles: the packed X of one (k·tile·2 bytes) stays in L2; scratch from
// bf16_tile_scratch.
constexpr int64_t kBf16TileFloats = 131072;
int64_t bf16_tile(int64_t k) { return std::max<int64_t>(32, kBf16TileFloats / k / 32 * 32); }
int64_t bf16_tile_scratch(int64_t k, int64_t n) {
  return detail::gemm_bf16_scratch_floats(k, std::min(bf16_tile(k), n));
}

void gemm_bf16_tiled(const detail::Bf16Matrix& w, const float* x, int64_t x_stride, int64_t n,
                     float* scratch, float* y, int64_t y_stride, const float* bias,
                     const Epilogue& epi) {
  const int64_t tile = bf16_tile(w.depth);
  for (int64_t c0 = 0; c0 < n; c0 += tile) {
    const int64_t cols = std::min(tile, n - c0);
    detail::gemm_bf16(w, x + c0, x_stride, cols, scratch, y + c0, y_stride);
    for (int64_t o = 0; o < w.rows; ++o) {
      detail::epilogue_row(epi, bias[o], y + o * y_stride + c0, nullptr, cols);
    }
  }
}

// im2col of output pixels [q0, q1), one row of the column matrix at a time: row (c, a, b) holds
// x[c, i·s − pt + a·d, j·s − pl + b·d] for each output pixel q = i·wo + j, zero outside the map.
// Each row is made in `row` (q1 − q0 floats) and handed to emit(row index, row): the float32 path
// packs it straight into the GEMM's panels, the bf16 path copies it into its column matrix. Walked
// one output row segment at a time: zeros left and right of the columns inside the map and a copy
// (stride 1) or a strided gather between them, so the inner loops have no branch.
template <typename Emit>
void im2col_tile(const float* x, int64_t cin, const Geometry& g, const Conv2dParams& p, int64_t q0,
                 int64_t q1, float* row, Emit&& emit) {
  for (int64_t c = 0; c < cin; ++c) {
    const float* xc = x + c * g.h * g.w;
    for (int64_t a = 0; a < g.kh; ++a) {
      for (int64_t b = 0; b < g.kw; ++b) {
        float* dst = row - q0;
        const int64_t off = b * p.dilation - p.pad_left;
        int64_t in0, in1;
        columns_inside(g, p, off, &in0, &in1);
        for (int64_t q = q0; q < q1;) {
          const int64_t i = q / g.wo, j0 = q % g.wo;
          const int64_t j1 = std::min(g.wo, j0 + (q1 - q));
          float* seg = dst + q - j0;  // seg[j] is output column j of this row
          q += j1 - j0;
          const int64_t r = i * p.stride_h - p.pad_top + a * p.dilation;
          if (r < 0 || r >= g.h) {
            std::fill(seg + j0, seg + j1, 0.0f);
            continue;
          }
          const float* xr = xc + r * g.w + off;
          const int64_t l = std::clamp(in0, j0, j1), u = std::clamp(in1, l, j1);
          std::fill(seg + j0, seg + l, 0.0f);
          if (p.stride_w == 1) {
            std::copy(xr + l, xr + u, seg + l);
          } else {
            int64_t j = l;
            if (p.stride_w == 2) {
              // Eight columns at a time from 16 floats (the compiler leaves the strided loop
              // scalar: it was half of the stem's 3×3 stride-2 conv). The odd float after the
              // last one kept may lie past the row, so the last column is always left to the
              // scalar loop.
              for (; j + 8 < u; j += 8) detail::store8(seg + j, detail::load8_even(xr + 2 * j));
            }
            for (; j < u; ++j) seg[j] = xr[j * p.stride_w];
          }
          std::fill(seg + u, seg + j1, 0.0f);
        }
        emit((c * g.kh + a) * g.kw + b, static_cast<const float*>(row));
      }
    }
  }
}

}  // namespace

void conv2d_ref(ConstTensorView x, const ConvWeights& w, const Conv2dParams& p, const Epilogue& epi,
                TensorView y) {
  const Geometry g = geometry(x.shape(), w.weight.shape(), p);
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
    : w_(std::move(weights)), weight_shape_(w_.weight.shape()), p_(params), epi_(epilogue) {
  if (w_.weight.rank() != 4 || w_.bias.numel() != w_.weight.dim(0) || p_.groups < 1 ||
      w_.weight.dim(0) % p_.groups != 0 || p_.stride_h < 1 || p_.stride_w < 1 || p_.dilation < 1) {
    throw Error("Conv2d", "inconsistent weights " + w_.weight.shape().str() + " / params");
  }
}

Shape Conv2d::output_shape(const Shape& in) const {
  if (in.rank != 3 || in[0] != weight_shape_[1] * p_.groups) {
    throw Error("Conv2d", "input " + in.str() + " does not match weights " + weight_shape_.str() +
                              " with groups " + std::to_string(p_.groups));
  }
  const Geometry g = geometry(in, weight_shape_, p_);
  if (g.ho <= 0 || g.wo <= 0) throw Error("Conv2d", "input " + in.str() + " is too small");
  return Shape{g.cout, g.ho, g.wo};
}

void Conv2d::prepare(const Shape& in) {
  output_shape(in);  // validates the input against the weights
  const Geometry g = geometry(in, weight_shape_, p_);
  const int64_t cin_g = g.cin / p_.groups;
  prepared_ = in;
  if (p_.groups == g.cin && p_.groups == g.cout) {
    algo_ = Algo::kDepthwise;
  } else if (g.kh * g.kw > 1
                 ? (cin_g * g.kh * g.kw * (g.cout / p_.groups) <= kDirectMaxMacsPerPixel &&
                    g.cout / p_.groups < kGemmMinOutChannels) ||
                       (w_.precision == Precision::kFloat32 && p_.stride_h == 1 &&
                        g.cout / p_.groups <= kFixedDirectMaxOutChannels &&
                        detail::has_fixed_kernel(in, weight_shape_, output_shape(in), p_))
                 : std::min(cin_g, g.cout / p_.groups) < kGemmMinChannels1x1) {
    algo_ = Algo::kDirect;
  } else if (g.kh == 1 && g.kw == 1 && p_.stride_h == 1 && p_.stride_w == 1 && p_.groups == 1 &&
             p_.pad_top == 0 && p_.pad_left == 0 && p_.pad_bottom == 0 && p_.pad_right == 0) {
    algo_ = Algo::kGemm1x1;
  } else {
    algo_ = Algo::kIm2colGemm;
  }
  // The register-blocked kernel covers strides 1 and 2; other strides keep the row loop.
  fast_direct_ =
      (algo_ == Algo::kDirect || algo_ == Algo::kDepthwise) && detail::supports_direct(p_);
  if (fast_direct_ && packed_.data() == nullptr) {
    packed_ = detail::pack_direct_weights(w_.weight, p_.groups);
  }
  // The GEMM algorithms run packed weights: float32 per group, bf16 for ungrouped GEMMs (the
  // model has no grouped conv that is not depthwise); grouped bf16 convs stay float32.
  const bool gemm = algo_ == Algo::kGemm1x1 || algo_ == Algo::kIm2colGemm;
  const int64_t cout_g = g.cout / p_.groups;
  const bool bf16 = w_.precision == Precision::kBfloat16 && p_.groups == 1;
  if (gemm && !bf16 && f32_ == nullptr) {
    // One packed matrix per group; the algorithm depends on the weights' shape only, so the
    // float32 weight is dead from here on, as for bf16 below (the packed copy replaces it).
    auto packs = std::make_shared<std::vector<detail::F32Matrix>>();
    const int64_t k = cin_g * g.kh * g.kw;
    for (int64_t grp = 0; grp < p_.groups; ++grp) {
      packs->push_back(detail::pack_f32_weights(w_.weight.data() + grp * cout_g * k, cout_g, k));
    }
    f32_ = std::move(packs);
    w_.weight = Tensor();
  }
  if (gemm && bf16 && bf16_ == nullptr) {
    if (!precision_supported(w_.precision)) {
      throw Error("Conv2d", precision_unsupported_reason(w_.precision));
    }
    bf16_ = std::make_shared<const detail::Bf16Matrix>(
        detail::pack_bf16_weights(w_.weight.data(), g.cout, cin_g * g.kh * g.kw));
    // The algorithm depends on the weights' shape only, so no later prepare() (another input
    // size) goes back to float32: the float32 copy is dead from here on.
    w_.weight = Tensor();
  }
}

void Conv2d::forward(ConstTensorView x, Tensor& y, ThreadPool& pool) const {
  y.reshape(output_shape(x.shape()));
  forward(x, y.view(), pool);
}

void Conv2d::forward_add(ConstTensorView x, ConstTensorView residual, TensorView y,
                         ThreadPool& pool) const {
  if (residual.shape() != y.shape()) {
    throw Error("Conv2d", "residual " + residual.shape().str() + " but output " + y.shape().str());
  }
  if (fast_direct_ && x.shape() == prepared_) {
    detail::conv2d_direct(x, w_.weight, packed_, w_.bias.data(), p_, epi_, y, pool,
                          residual.data());
    return;
  }
  forward(x, y, pool);  // checks x against the prepared shape
  add_inplace(y, residual, pool);
}

void Conv2d::forward(ConstTensorView x, TensorView y, ThreadPool& pool) const {
  if (x.shape() != prepared_) {
    throw Error("Conv2d", "input " + x.shape().str() + " but prepared for " + prepared_.str());
  }
  const Geometry g = geometry(x.shape(), weight_shape_, p_);
  const int64_t hw = g.ho * g.wo;
  const int64_t cin_g = g.cin / p_.groups, cout_g = g.cout / p_.groups;
  const float* wt = w_.weight.data();
  const float* bias = w_.bias.data();

  switch (algo_) {
    case Algo::kDepthwise:
    case Algo::kDirect: {
      if (fast_direct_) {
        detail::conv2d_direct(x, w_.weight, packed_, bias, p_, epi_, y, pool);
        return;
      }
      // One task per (output channel, output row): accumulate every tap into the row, then the
      // epilogue. Rows are independent, so any split over threads gives the same result.
      pool.parallel_for(
          g.cout * g.ho,
          [&](int64_t begin, int64_t end) {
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
              detail::epilogue_row(epi_, bias[o], out, nullptr, g.wo);
            }
          },
          4);
      return;
    }
    case Algo::kGemm1x1: {
      // Y[Cout, HW] = W[Cout, Cin] · X[Cin, HW], split over column blocks. Every thread's scratch
      // is sized for the longest piece, once, before the call (thread_pool.h); each piece uses it.
      if (bf16_ != nullptr) {
        const int64_t floats = bf16_tile_scratch(g.cin, pool.max_piece(hw, kColumnGrain));
        pool.reserve_scratch(floats);
        pool.parallel_for_chunks(
            hw,
            [&](int chunk, int64_t begin, int64_t end) {
              float* scratch = pool.scratch(chunk, floats);
              gemm_bf16_tiled(*bf16_, x.data() + begin, hw, end - begin, scratch, y.data() + begin,
                              hw, bias, epi_);
            },
            kColumnGrain);
        return;
      }
      const detail::F32Matrix& w = (*f32_)[0];
      const int64_t tile = f32_tile(g.cin);
      const detail::GemmOutput out = gemm_output(epi_);
      const int64_t floats =
          detail::packed_x_floats(g.cin, std::min(tile, pool.max_piece(hw, kColumnGrain)));
      pool.reserve_scratch(floats);
      pool.parallel_for_chunks(
          hw,
          [&](int chunk, int64_t begin, int64_t end) {
            float* xp = pool.scratch(chunk, floats);
            for (int64_t t0 = begin; t0 < end; t0 += tile) {
              const int64_t cols = std::min(tile, end - t0);
              detail::gemm_f32(w, x.data() + t0, hw, cols, bias, xp, y.data() + t0, hw, out);
              finish_tile(epi_, g.cout, y.data() + t0, hw, cols);
            }
          },
          kColumnGrain);
      return;
    }
    case Algo::kIm2colGemm: {
      // im2col one column tile at a time into the thread's scratch, then its GEMM: the tile
      // (k × tile floats, packed as it is made) is still in L2 when the GEMM reads it, and no
      // conv keeps a whole [k, H_out·W_out] matrix alive between frames.
      const int64_t k = cin_g * g.kh * g.kw;
      if (bf16_ != nullptr) {
        // The fp32 column tile, then its bf16 pairs, then one column-matrix row (64-byte aligned:
        // 16 floats), sized for the longest piece's tile and laid out so for every piece.
        const int64_t tile = bf16_tile(k);
        const int64_t cap = std::min(tile, pool.max_piece(hw, kColumnGrain));
        const int64_t col_floats = (k * cap + 15) / 16 * 16;
        const int64_t pairs = bf16_tile_scratch(k, cap);
        pool.reserve_scratch(col_floats + pairs + cap);
        pool.parallel_for_chunks(
            hw,
            [&](int chunk, int64_t begin, int64_t end) {
              float* col = pool.scratch(chunk, col_floats + pairs + cap);
              float* row = col + col_floats + pairs;
              for (int64_t t0 = begin; t0 < end; t0 += tile) {
                const int64_t t1 = std::min(end, t0 + tile), cols = t1 - t0;
                im2col_tile(x.data(), g.cin, g, p_, t0, t1, row, [&](int64_t i, const float* r) {
                  std::copy(r, r + cols, col + i * cols);
                });
                gemm_bf16_tiled(*bf16_, col, cols, cols, col + col_floats, y.data() + t0, hw, bias,
                                epi_);
              }
            },
            kColumnGrain);
        return;
      }
      const int64_t tile = f32_tile(k);
      const detail::GemmOutput out = gemm_output(epi_);
      // The packed panels, then one column-matrix row behind them (64-byte aligned: 16 floats),
      // sized for the longest piece's tile and laid out so for every piece.
      const int64_t cap = std::min(tile, pool.max_piece(hw, kColumnGrain));
      const int64_t packed = (detail::packed_x_floats(k, cap) + 15) / 16 * 16;
      pool.reserve_scratch(packed + cap);
      for (int64_t grp = 0; grp < p_.groups; ++grp) {
        const detail::F32Matrix& w = (*f32_)[grp];
        const float* xg = x.data() + grp * cin_g * g.h * g.w;
        float* yg = y.data() + grp * cout_g * hw;
        pool.parallel_for_chunks(
            hw,
            [&](int chunk, int64_t begin, int64_t end) {
              float* xp = pool.scratch(chunk, packed + cap);
              float* row = xp + packed;
              for (int64_t t0 = begin; t0 < end; t0 += tile) {
                const int64_t t1 = std::min(end, t0 + tile), cols = t1 - t0;
                im2col_tile(xg, cin_g, g, p_, t0, t1, row, [&](int64_t i, const float* r) {
                  detail::pack_x_row(r, i, k, cols, xp);
                });
                detail::gemm_f32_packed(w, xp, cols, bias + grp * cout_g, yg + t0, hw, out);
                finish_tile(epi_, cout_g, yg + t0, hw, cols);
              }
            },
            kColumnGrain);
      }
      return;
    }
  }
}

}  // namespace jfd3
