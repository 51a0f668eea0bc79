#include "conv_direct.h"

#include <algorithm>
#include <cmath>

#include "vec8.h"

namespace jfd3 {
namespace detail {
namespace {

// Input column of output column j is j·S − pl + b·d (S the stride, both directions).
template <int S>
inline V8 load_taps(const float* p) {
  static_assert(S == 1 || S == 2, "strides 1 and 2 only");
  return S == 1 ? load8(p) : load8_even(p);
}

struct Dims {
  int64_t cin_g, h, w, kh, kw, ho, wo;
  int64_t pt, pl, d;
};

// One output pixel of the block, with bounds checks (the border columns and the tail).
template <int B, int S>
inline void pixel(const float* x, const float* wk, const Dims& g, int64_t i, int64_t j,
                  float* const* out) {
  float acc[B];
  for (int o = 0; o < B; ++o) acc[o] = 0.0f;
  for (int64_t c = 0; c < g.cin_g; ++c) {
    for (int64_t a = 0; a < g.kh; ++a) {
      const int64_t r = i * S - g.pt + a * g.d;
      if (r < 0 || r >= g.h) continue;
      const float* xr = x + (c * g.h + r) * g.w;
      const float* wr = wk + (c * g.kh + a) * g.kw * B;
      for (int64_t b = 0; b < g.kw; ++b) {
        const int64_t s = j * S - g.pl + b * g.d;
        if (s < 0 || s >= g.w) continue;
        for (int o = 0; o < B; ++o) acc[o] += wr[b * B + o] * xr[s];
      }
    }
  }
  for (int o = 0; o < B; ++o) out[o][j] = acc[o];
}

// The taps of one input row into R output rows: at stride 1 without dilation, input row r feeds
// output row i + q through kernel row a = r − (i − pt) − q; wq[q] is that kernel row's weights, or
// null where a lies outside [0, kh). acc[q][o][n] is output row i + q, channel o, vector n.
template <int B, int N, int R, int S>
inline void row_taps(const float* xr, const float* const* wq, const Dims& g, V8 (*acc)[B][N]) {
  for (int64_t b = 0; b < g.kw; ++b) {
    V8 xv[N];
    for (int n = 0; n < N; ++n) xv[n] = load_taps<S>(xr + b * g.d + 8 * S * n);
    for (int q = 0; q < R; ++q) {
      if (wq[q] == nullptr) continue;
      for (int o = 0; o < B; ++o) {
        const float wv = wq[q][b * B + o];
        for (int n = 0; n < N; ++n) acc[q][o][n] += wv * xv[n];
      }
    }
  }
}

// Floats of an input row that one vector of 8 output pixels reads: (kw − 1)·d + 8·S.
inline int64_t vector_span(const Dims& g, int S) { return (g.kw - 1) * g.d + 8 * S; }
// The border vectors' zero-padded row copy holds at most this many floats.
constexpr int64_t kMaxBorderSpan = 64;

// N vectors of 8 output pixels starting at column j, in R output rows i .. i + R − 1 (R = 2 only
// at stride 1 without dilation, where the rows share all but one input row), all taps inside the
// map's columns. Why R = 2: with one or two output channels, one row holds too few independent
// sums to hide the FMA latency (2 × 2 accumulators against the 8 that two FMA pipes of 4-cycle
// latency need) and each loaded input vector feeds only B FMAs; two rows double both.
// Border (N = 1): some taps of the vector fall outside the map's columns; each input row's span is
// copied with zeros outside the map, which add nothing (w·0 + acc = acc), so every lane sums what
// pixel() sums, in its order. Needs vector_span ≤ kMaxBorderSpan.
template <int B, int N, int R, int S, bool Border = false>
inline void vectors(const float* x, const float* wk, const Dims& g, int64_t i, int64_t j,
                    float* const* const* out) {
  static_assert(!Border || N == 1, "border vectors one at a time");
  static_assert(R == 1 || (R == 2 && S == 1), "row pairs at stride 1 only");
  V8 acc[R][B][N];
  for (int q = 0; q < R; ++q) {
    for (int o = 0; o < B; ++o) {
      for (int n = 0; n < N; ++n) acc[q][o][n] = V8{};
    }
  }
  // Input rows i·S − pt + t·d, t < kh + R − 1, feed the R output rows (d = 1 where R = 2); with
  // R = 1, t is the kernel row itself.
  for (int64_t c = 0; c < g.cin_g; ++c) {
    for (int64_t t = 0; t < g.kh + R - 1; ++t) {
      const int64_t r = i * S - g.pt + t * g.d;
      if (r < 0 || r >= g.h) continue;
      const float* wq[R];
      for (int q = 0; q < R; ++q) {
        const int64_t a = t - q;
        wq[q] = a >= 0 && a < g.kh ? wk + (c * g.kh + a) * g.kw * B : nullptr;
      }
      const float* xr = x + (c * g.h + r) * g.w;
      if constexpr (Border) {
        float padded[kMaxBorderSpan];
        const int64_t first = j * S - g.pl, span = vector_span(g, S);
        for (int64_t m = 0; m < span; ++m) {
          const int64_t col = first + m;
          padded[m] = col >= 0 && col < g.w ? xr[col] : 0.0f;
        }
        row_taps<B, N, R, S>(padded, wq, g, acc);
      } else {
        row_taps<B, N, R, S>(xr + j * S - g.pl, wq, g, acc);
      }
    }
  }
  for (int q = 0; q < R; ++q) {
    for (int o = 0; o < B; ++o) {
      for (int n = 0; n < N; ++n) store8(out[q][o] + j + 8 * n, acc[q][o][n]);
    }
  }
}

// Output rows i .. i + R − 1 of a block of B output channels (out[q][o]: row i + q of channel o).
// A scalar pixel costs about as much as a vector of eight, so wherever the map is a vector wide
// the columns that do not fill whole vectors are vectors too, over columns already done: a vector
// stores its sums (it does not add to the row) and each lane sums its taps in pixel()'s order,
// so the overlap rewrites the same values. The tail and the borders were most of the time of the
// 5×5 depthwise convs on 40- and 20-column maps, and a third of the 8-channel convs' at 160.
template <int B, int R, int S>
void block_rows(const float* x, const float* wk, const Dims& g, int64_t i,
                float* const* const* out) {
  // Vectors of output columns [j, je) whose loads all lie inside the row [0, w): the first input
  // j·S − pl ≥ 0, and the last one loaded, (je − 1)·S + S − 1 − pl + (kw−1)·d, ≤ w − 1 (at stride
  // 2 the odd float after the last tap is loaded too), i.e. je·S − pl + (kw−1)·d ≤ w.
  const int64_t jl = std::min((g.pl + S - 1) / S, g.wo);
  const int64_t jr = std::max(jl, std::min(g.wo, (g.w + g.pl - (g.kw - 1) * g.d) / S));
  const bool border_vectors = g.wo >= 8 && vector_span(g, S) <= kMaxBorderSpan;
  if (border_vectors) {
    for (int64_t j = 0; j < jl; j += 8)
      vectors<B, 1, R, S, true>(x, wk, g, i, std::min(j, g.wo - 8), out);
  } else {
    for (int q = 0; q < R; ++q) {
      for (int64_t j = 0; j < jl; ++j) pixel<B, S>(x, wk, g, i + q, j, out[q]);
    }
  }
  int64_t j = jl;
  if constexpr (B * R <= 4) {
    // Three vectors (24 pixels) where the accumulators fit the 16 AVX registers (B·R·3 ≤ 12):
    // each loaded weight feeds three FMAs and the FMA chains are longer; 11–21% faster than two
    // vectors on the UNet's and the stem's 2–16-channel convs (best of 200 calls, 1 thread).
    for (; j + 24 <= jr; j += 24) vectors<B, 3, R, S>(x, wk, g, i, j, out);
  }
  for (; j + 16 <= jr; j += 16) vectors<B, 2, R, S>(x, wk, g, i, j, out);
  for (; j + 8 <= jr; j += 8) vectors<B, 1, R, S>(x, wk, g, i, j, out);
  if (j < jr && jr - jl >= 8) {
    vectors<B, 1, R, S>(x, wk, g, i, jr - 8, out);  // the inside tail, ending at jr
    j = jr;
  }
  if (border_vectors) {
    for (; j < g.wo; j += 8) vectors<B, 1, R, S, true>(x, wk, g, i, std::min(j, g.wo - 8), out);
  }
  for (int q = 0; q < R; ++q) {
    for (int64_t t = j; t < g.wo; ++t) pixel<B, S>(x, wk, g, i + q, t, out[q]);
  }
}

// Rows i .. i + rows − 1 of a block of nb channels (rows = 2 only where conv2d_direct pairs rows).
template <int S>
void block_rows_n(int nb, int rows, const float* x, const float* wk, const Dims& g, int64_t i,
                  float* const* const* out) {
  if (rows == 2) {
    if constexpr (S == 1) {
      if (nb == 2) return block_rows<2, 2, 1>(x, wk, g, i, out);
      return block_rows<1, 2, 1>(x, wk, g, i, out);
    }
  }
  switch (nb) {
    case 4:
      return block_rows<4, 1, S>(x, wk, g, i, out);
    case 3:
      return block_rows<3, 1, S>(x, wk, g, i, out);
    case 2:
      return block_rows<2, 1, S>(x, wk, g, i, out);
    default:
      return block_rows<1, 1, S>(x, wk, g, i, out);
  }
}

// Kernels with the kernel size K and the stride S fixed at compile time, for the model's shapes
// (fixed_kernel, depthwise_kernel below): the loops over the taps have constant trip counts, so
// the compiler unrolls them and keeps the kernel-row choice and the row-pair bookkeeping out of
// the inner loop, where the generic kernel above pays for them per input row. Same sums as the
// generic kernel, in the same order (the tests compare both with conv2d_ref). Best of 200 calls
// at 1 thread, 512×640 maps, against the generic kernel: 1.26–1.86× on the FDD's 3×3 shapes,
// 1.42–1.73× on its 1×1 ones, 1.10× on the stem's 2×2, 1.21–1.43× on the FDD's stride-2 convs,
// 1.26–1.34× on the depthwise 5×5 and 7×7 ones and 1.47–1.53× on the 3×3 stride-2 depthwise ones;
// the FDD 1.28× over the frame. Applying the epilogue in the registers before the store, tried
// here too, was slower on all but the 2×2 (0.75–1.10×), as in the generic kernel.
//
// Without a padded copy (fixed_kernel): "same"-size convs, K = 1, 2 or 3 at stride 1 with padding
// P = (K − 1) / 2 left and top and K − 1 − P right and bottom, and 3×3 convs at stride 2 with
// padding 1 that halve an even width; at most kMaxFixedCin input channels, at least 16 output
// columns. The first and last vector of a row read the padding column as a zero shifted into the
// vector; rows outside the map are skipped, as pixel() skips them.
constexpr int64_t kMaxFixedCin = 16;
// Input rows one pass reads per channel, at most: K − 1 + R for K ≤ 7 (the depthwise convs below).
constexpr int kRowTable = 8;
enum Edge { kInside, kLeft, kRight };

template <int K>
constexpr int kPadBefore = (K - 1) / 2;  // left and top; K − 1 − this right and bottom

// The 8 odd-indexed floats of p[0..16).
inline V8 load8_odd(const float* p) {
  return __builtin_shufflevector(load8(p), load8(p + 8), 1, 3, 5, 7, 9, 11, 13, 15);
}

// Vector n of the N at output column j, kernel column b: the inputs x[j·S − P + b + 8·S·n + S·l]
// of its lanes l. kLeft (j = 0, N = 1): lane 0 of b = 0 is the left padding. kRight (j = wo − 8,
// N = 1): at stride 1 lane 7 of b = K − 1 is the right padding; at stride 2 (w = 2·wo, no right
// padding read) b = 2 takes the odd floats of x[2j .. 2j + 16), not the even ones of
// x[2j + 1 .. 2j + 17), whose last lies past the row.
template <int K, int S, Edge E>
inline V8 tap(const float* xr, int64_t j, int b, int n) {
  const V8 zero{};
  if constexpr (S == 2) {  // K = 3, padding 1, the width twice wo (fixed_kernel)
    if (E == kLeft && b == 0) {
      return __builtin_shufflevector(zero, load8_even(xr + 1), 0, 8, 9, 10, 11, 12, 13, 14);
    }
    if (E == kRight && b == 2) return load8_odd(xr + 2 * j);
    return load8_even(xr + 2 * j - kPadBefore<K> + b + 16 * n);
  }
  if (E == kLeft && b == 0) {
    return __builtin_shufflevector(zero, load8(xr), 0, 8, 9, 10, 11, 12, 13, 14);
  }
  if (E == kRight && b == K - 1) {
    return __builtin_shufflevector(load8(xr + j), zero, 1, 2, 3, 4, 5, 6, 7, 8);
  }
  return load8(xr + j - kPadBefore<K> + b + 8 * n);
}

// N vectors of 8 output pixels from column j in R output rows (a row pair as in vectors(), at
// stride 1) for B output channels. rows[c][t] is input row i·S − P + t of channel c, null outside
// the map. Each lane adds its taps in pixel()'s order (channel, kernel row, kernel column),
// skipping the same rows and adding the padding columns' zeros (w·0 + acc = acc).
template <int K, int S, int B, int N, int R, Edge E>
inline void vectors_fixed(const float* const (*rows)[kRowTable], int64_t cin, const float* wk,
                          int64_t j, float* const* const* out) {
  static_assert(R == 1 || S == 1, "row pairs at stride 1 only");
  static_assert(K - 1 + R <= kRowTable, "row table too small");
  V8 acc[R][B][N];
  for (int q = 0; q < R; ++q) {
    for (int o = 0; o < B; ++o) {
      for (int n = 0; n < N; ++n) acc[q][o][n] = V8{};
    }
  }
  for (int64_t c = 0; c < cin; ++c) {
#pragma GCC unroll 8
    for (int t = 0; t < K - 1 + R; ++t) {
      const float* xr = rows[c][t];
      if (xr == nullptr) continue;
#pragma GCC unroll 8
      for (int b = 0; b < K; ++b) {
        V8 xv[N];
        for (int n = 0; n < N; ++n) xv[n] = tap<K, S, E>(xr, j, b, n);
#pragma GCC unroll 2
        for (int q = 0; q < R; ++q) {
          const int a = t - q;
          if (a < 0 || a >= K) continue;
          const float* wv = wk + ((c * K + a) * K + b) * B;
          for (int o = 0; o < B; ++o) {
            for (int n = 0; n < N; ++n) acc[q][o][n] += wv[o] * xv[n];
          }
        }
      }
    }
  }
  for (int q = 0; q < R; ++q) {
    for (int o = 0; o < B; ++o) {
      for (int n = 0; n < N; ++n) store8(out[q][o] + j + 8 * n, acc[q][o][n]);
    }
  }
}

// Output rows i .. i + R − 1 of a block of B channels, wo ≥ 16: the left edge vector (P > 0),
// inside vectors of 24 (where the accumulators fit, B·R ≤ 4), 16 and 8, an overlapping inside
// tail (same sums, as in block_rows), the right edge vector (right padding, or stride 2).
template <int K, int S, int B, int R>
void block_rows_fixed(const float* x, const float* wk, const Dims& g, int64_t i,
                      float* const* const* out) {
  constexpr int pad = kPadBefore<K>;
  const float* rows[kMaxFixedCin][kRowTable];
  for (int64_t c = 0; c < g.cin_g; ++c) {
    for (int t = 0; t < K - 1 + R; ++t) {
      const int64_t r = i * S - pad + t;
      rows[c][t] = r >= 0 && r < g.h ? x + (c * g.h + r) * g.w : nullptr;
    }
  }
  const int64_t cin = g.cin_g, wo = g.wo;
  // At stride 2 the last vector is an edge one too: its last tap is the map's last column, and
  // an inside load of it would read one float past the row.
  constexpr bool left = pad > 0, right = S == 2 || K - 1 - pad > 0;
  const int64_t end = right ? wo - 8 : wo;  // the inside vectors' columns: [j, end)
  int64_t j = 0;
  if constexpr (left) {
    vectors_fixed<K, S, B, 1, R, kLeft>(rows, cin, wk, 0, out);
    j = 8;
  }
  if constexpr (B * R <= 4) {
    for (; j + 24 <= end; j += 24) vectors_fixed<K, S, B, 3, R, kInside>(rows, cin, wk, j, out);
  }
  for (; j + 16 <= end; j += 16) vectors_fixed<K, S, B, 2, R, kInside>(rows, cin, wk, j, out);
  for (; j + 8 <= end; j += 8) vectors_fixed<K, S, B, 1, R, kInside>(rows, cin, wk, j, out);
  if (j < end) vectors_fixed<K, S, B, 1, R, kInside>(rows, cin, wk, end - 8, out);
  if constexpr (right) vectors_fixed<K, S, B, 1, R, kRight>(rows, cin, wk, wo - 8, out);
}

template <int K, int S>
void block_rows_fixed_n(int nb, int rows, const float* x, const float* wk, const Dims& g, int64_t i,
                        float* const* const* out) {
  if constexpr (S == 1) {
    if (rows == 2) {
      if (nb == 2) return block_rows_fixed<K, S, 2, 2>(x, wk, g, i, out);
      return block_rows_fixed<K, S, 1, 2>(x, wk, g, i, out);
    }
  }
  switch (nb) {
    case 4:
      return block_rows_fixed<K, S, 4, 1>(x, wk, g, i, out);
    case 3:
      return block_rows_fixed<K, S, 3, 1>(x, wk, g, i, out);
    case 2:
      return block_rows_fixed<K, S, 2, 1>(x, wk, g, i, out);
    default:
      return block_rows_fixed<K, S, 1, 1>(x, wk, g, i, out);
  }
}

// The block_rows_fixed kernel for this conv, or null where the generic one runs (or, for a
// depthwise conv, depthwise_padded): the FDD's convs, the stem's 2×2 and the 3×3 stride-2
// downsampling convs, the backbone's depthwise ones among them (for those, copying each plane
// with its padding was most of the time).
using BlockRowsFn = void (*)(int, int, const float*, const float*, const Dims&, int64_t,
                             float* const* const*);
BlockRowsFn fixed_kernel(const Dims& g, const Conv2dParams& p) {
  if (g.d != 1 || g.kh != g.kw || g.wo < 16 || g.cin_g > kMaxFixedCin) return nullptr;
  if (p.stride_h == 2) {
    const bool halving =
        g.kh == 3 && g.pt == 1 && g.pl == 1 && g.w == 2 * g.wo && g.ho == (g.h - 1) / 2 + 1;
    return halving ? block_rows_fixed_n<3, 2> : nullptr;
  }
  const bool same = p.stride_h == 1 && g.kh <= 3 && g.pt == (g.kh - 1) / 2 &&
                    g.pl == (g.kw - 1) / 2 && g.ho == g.h && g.wo == g.w;
  if (!same) return nullptr;
  switch (g.kh) {
    case 3:
      return block_rows_fixed_n<3, 1>;
    case 2:
      return block_rows_fixed_n<2, 1>;
    default:
      return block_rows_fixed_n<1, 1>;
  }
}

// One depthwise channel's output rows i .. i + R − 1 over its zero-padded copy (depthwise_padded:
// every tap inside the copy, wo ≥ 8): inside vectors of 24, 16 and 8 and an overlapping tail. The
// 5×5 and 7×7 convs (the backbone's light blocks, FSGM's LePE).
template <int K, int S, int R>
void depthwise_rows_fixed(const float* pad, const Dims& gp, const float* wk, int64_t i,
                          float* const* const* out) {
  const float* rows[1][kRowTable];
  for (int t = 0; t < K - 1 + R; ++t) rows[0][t] = pad + (i * S + t) * gp.w + kPadBefore<K>;
  const int64_t wo = gp.wo;
  int64_t j = 0;
  for (; j + 24 <= wo; j += 24) vectors_fixed<K, S, 1, 3, R, kInside>(rows, 1, wk, j, out);
  for (; j + 16 <= wo; j += 16) vectors_fixed<K, S, 1, 2, R, kInside>(rows, 1, wk, j, out);
  for (; j + 8 <= wo; j += 8) vectors_fixed<K, S, 1, 1, R, kInside>(rows, 1, wk, j, out);
  if (j < wo) vectors_fixed<K, S, 1, 1, R, kInside>(rows, 1, wk, wo - 8, out);
}

using DepthwiseRowsFn = void (*)(const float*, const Dims&, const float*, int64_t,
                                 float* const* const*);
// The depthwise_rows_fixed kernel for `rows` output rows per pass (2 at stride 1, else 1), or
// null where block_rows runs.
DepthwiseRowsFn depthwise_kernel(const Dims& gp, int stride, int rows) {
  if (gp.d != 1 || gp.kh != gp.kw || gp.wo < 8) return nullptr;
  const int key = gp.kh * 100 + stride * 10 + rows;
  switch (key) {
    case 312:
      return depthwise_rows_fixed<3, 1, 2>;
    case 311:
      return depthwise_rows_fixed<3, 1, 1>;
    case 321:
      return depthwise_rows_fixed<3, 2, 1>;
    case 512:
      return depthwise_rows_fixed<5, 1, 2>;
    case 511:
      return depthwise_rows_fixed<5, 1, 1>;
    case 521:
      return depthwise_rows_fixed<5, 2, 1>;
    case 712:
      return depthwise_rows_fixed<7, 1, 2>;
    case 711:
      return depthwise_rows_fixed<7, 1, 1>;
    default:
      return nullptr;
  }
}

}  // namespace

bool epilogue_in_one_pass(Act act) { return act == Act::kNone || act == Act::kReLU; }

void epilogue_row(const Epilogue& epi, float bias, float* y, const float* residual, int64_t n) {
  if (!epilogue_in_one_pass(epi.act)) {
    if (bias != 0.0f) {
      for (int64_t k = 0; k < n; ++k) y[k] += bias;
    }
    activate_inplace(epi.act, y, n);
    if (epi.post_scale == 1.0f && epi.post_bias == 0.0f && residual == nullptr) return;
    bias = 0.0f;
  }
  const float floor = epi.act == Act::kReLU ? 0.0f : -INFINITY;
  const float scale = epi.post_scale, shift = epi.post_bias;
  const V8 f = V8{} + floor;
  int64_t k = 0;
  for (; k + 8 <= n; k += 8) {
    V8 v = load8(y + k) + bias;
    v = scale * (v < f ? f : v) + shift;  // NaN stays NaN
    if (residual != nullptr) v += load8(residual + k);
    store8(y + k, v);
  }
  for (; k < n; ++k) {
    float v = y[k] + bias;
    v = scale * (v < floor ? floor : v) + shift;
    y[k] = residual != nullptr ? v + residual[k] : v;
  }
}

Tensor pack_direct_weights(const Tensor& weight, int groups) {
  const int64_t cout = weight.dim(0), cin_g = weight.dim(1), taps = weight.dim(2) * weight.dim(3);
  const int64_t cout_g = cout / groups;
  Tensor packed(Shape{cout * cin_g * taps});
  int64_t at = 0;
  for (int64_t grp = 0; grp < groups; ++grp) {
    for (int64_t o0 = 0; o0 < cout_g; o0 += kDirectBlock) {
      const int64_t nb = std::min<int64_t>(kDirectBlock, cout_g - o0);
      for (int64_t c = 0; c < cin_g; ++c) {
        for (int64_t t = 0; t < taps; ++t) {
          for (int64_t o = 0; o < nb; ++o) {
            packed[at++] = weight[((grp * cout_g + o0 + o) * cin_g + c) * taps + t];
          }
        }
      }
    }
  }
  return packed;
}

namespace {

// Depthwise convs (one input and one output channel per group), one task per channel: the
// channel's plane is copied with its zero padding into the thread's scratch, so that every output
// column of the copy is inside and runs as a vector. On the backbone's 20–80-column maps the
// border vectors' per-row padded copies and the per-row task overhead were most of the time: the
// 3×3 stride-2 downsampling convs ran at 4–9 GFLOPS, the 5×5 ones at 12–19.
void depthwise_padded(ConstTensorView x, const Dims& g, int stride, const float* packed,
                      const float* bias, const Epilogue& epi, TensorView y, ThreadPool& pool,
                      const float* residual) {
  const int64_t channels = x.dim(0), hw = g.ho * g.wo, taps = g.kh * g.kw;
  // The copy: rows [0, hp) hold input rows −pt .. hp − pt − 1, columns [0, wp) input columns
  // −pl ..; wide enough for the last vector's loads (at stride 2 the odd float after its last tap).
  Dims gp = g;
  gp.pt = gp.pl = 0;
  gp.h = std::max<int64_t>(g.pt + g.h, (g.ho - 1) * stride + (g.kh - 1) * g.d + 1);
  gp.w = std::max<int64_t>(g.pl + g.w, g.wo * stride + (g.kw - 1) * g.d + 1);
  const int64_t plane = gp.h * gp.w;
  const int64_t rows_per_pass = stride == 1 && g.d == 1 ? 2 : 1;  // see vectors()
  const DepthwiseRowsFn fixed_pairs = depthwise_kernel(gp, stride, 2);
  const DepthwiseRowsFn fixed_single = depthwise_kernel(gp, stride, 1);
  pool.reserve_scratch(plane);  // for every thread, before the call (thread_pool.h)
  pool.parallel_for_chunks(
      channels,
      [&](int chunk, int64_t begin, int64_t end) {
        float* pad = pool.scratch(chunk, plane);
        for (int64_t c = begin; c < end; ++c) {
          std::fill(pad, pad + plane, 0.0f);
          const float* xc = x.data() + c * g.h * g.w;
          for (int64_t r = 0; r < g.h; ++r) {
            std::copy(xc + r * g.w, xc + (r + 1) * g.w, pad + (r + g.pt) * gp.w + g.pl);
          }
          const float* wk = packed + c * taps;
          for (int64_t i = 0; i < g.ho; i += rows_per_pass) {
            const int rows = static_cast<int>(std::min(rows_per_pass, g.ho - i));
            float* out_rows[2][kDirectBlock];
            float* const* out[2] = {out_rows[0], out_rows[1]};
            for (int q = 0; q < rows; ++q) out_rows[q][0] = y.data() + c * hw + (i + q) * g.wo;
            const DepthwiseRowsFn fixed = rows == 2 ? fixed_pairs : fixed_single;
            if (fixed != nullptr) {
              fixed(pad, gp, wk, i, out);
            } else if (stride == 2) {
              block_rows_n<2>(1, rows, pad, wk, gp, i, out);
            } else {
              block_rows_n<1>(1, rows, pad, wk, gp, i, out);
            }
            for (int q = 0; q < rows; ++q) {
              float* row = out_rows[q][0];
              epilogue_row(epi, bias[c], row, residual ? residual + (row - y.data()) : nullptr,
                           g.wo);
            }
          }
        }
      },
      1);
}

}  // namespace

namespace {

Dims dims(const Shape& x, const Shape& weight, const Shape& y, const Conv2dParams& p) {
  Dims g;
  g.cin_g = weight[1];
  g.h = x[1];
  g.w = x[2];
  g.kh = weight[2];
  g.kw = weight[3];
  g.ho = y[1];
  g.wo = y[2];
  g.pt = p.pad_top;
  g.pl = p.pad_left;
  g.d = p.dilation;
  return g;
}

}  // namespace

bool has_fixed_kernel(const Shape& x, const Shape& weight, const Shape& y, const Conv2dParams& p) {
  return supports_direct(p) && fixed_kernel(dims(x, weight, y, p), p) != nullptr;
}

void conv2d_direct(ConstTensorView x, const Tensor& weight, const Tensor& packed, const float* bias,
                   const Conv2dParams& p, const Epilogue& epi, TensorView y, ThreadPool& pool,
                   const float* residual) {
  const Dims g = dims(x.shape(), weight.shape(), y.shape(), p);
  const int64_t cout = weight.dim(0), cout_g = cout / p.groups, taps = g.kh * g.kw;
  const BlockRowsFn fixed_rows = fixed_kernel(g, p);
  // Depthwise convs without a fixed kernel run over a padded copy of each plane.
  if (g.cin_g == 1 && cout_g == 1 && fixed_rows == nullptr) {
    depthwise_padded(x, g, p.stride_h, packed.data(), bias, epi, y, pool, residual);
    return;
  }
  const int64_t blocks_per_group = (cout_g + kDirectBlock - 1) / kDirectBlock;
  const int64_t blocks = p.groups * blocks_per_group, hw = g.ho * g.wo;
  // Blocks of one or two output channels run two output rows per pass where the rows share their
  // input rows (stride 1, no dilation); see vectors().
  const int64_t rows_per_task = p.stride_h == 1 && g.d == 1 && cout_g <= 2 ? 2 : 1;
  const int64_t row_tasks = (g.ho + rows_per_task - 1) / rows_per_task;
  // One task per (block, group of output rows); rows are independent and each sums its taps in the
  // same order whatever the grouping, so any split over threads gives the same result.
  pool.parallel_for(
      blocks * row_tasks,
      [&](int64_t begin, int64_t end) {
        for (int64_t t = begin; t < end; ++t) {
          const int64_t blk = t / row_tasks, i = (t % row_tasks) * rows_per_task;
          const int rows = static_cast<int>(std::min(rows_per_task, g.ho - i));
          const int64_t grp = blk / blocks_per_group, o0 = (blk % blocks_per_group) * kDirectBlock;
          const int nb = static_cast<int>(std::min<int64_t>(kDirectBlock, cout_g - o0));
          const int64_t o_first = grp * cout_g + o0;
          const float* xg = x.data() + grp * g.cin_g * g.h * g.w;
          const float* wk = packed.data() + (grp * cout_g + o0) * g.cin_g * taps;
          float* out_rows[2][kDirectBlock];
          float* const* out[2] = {out_rows[0], out_rows[1]};
          for (int q = 0; q < rows; ++q) {
            for (int o = 0; o < nb; ++o)
              out_rows[q][o] = y.data() + (o_first + o) * hw + (i + q) * g.wo;
          }
          if (fixed_rows != nullptr) {
            fixed_rows(nb, rows, xg, wk, g, i, out);
          } else if (p.stride_h == 2) {
            block_rows_n<2>(nb, rows, xg, wk, g, i, out);
          } else {
            block_rows_n<1>(nb, rows, xg, wk, g, i, out);
          }
          const float* bb = bias + o_first;
          for (int q = 0; q < rows; ++q) {
            for (int o = 0; o < nb; ++o) {
              float* row = out_rows[q][o];
              epilogue_row(epi, bb[o], row, residual ? residual + (row - y.data()) : nullptr, g.wo);
            }
          }
        }
      },
      4);
}

}  // namespace detail
}  // namespace jfd3
