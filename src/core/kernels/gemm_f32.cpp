#include "gemm_f32.h"

#include <algorithm>
#include <cstring>

#include "vec8.h"

namespace jfd3 {
namespace detail {
namespace {

constexpr int kVectors = kGemmCols / 8;
static_assert(kGemmCols % 8 == 0 && kTokenCols % 8 == 0, "panels are whole vectors");
// The register blocks: rows · vectors accumulators, the vector loads of X and one broadcast take
// the 16 AVX registers (4 × 3 + 3 + 1 and 6 × 2 + 2 + 1).
static_assert(kGemmRows * kVectors + kVectors + 1 <= 16, "the conv block must fit the registers");
static_assert(kTokenRows * (kTokenCols / 8) + kTokenCols / 8 + 1 <= 16,
              "the token block must fit the registers");

int64_t round_up(int64_t v, int64_t to) { return (v + to - 1) / to * to; }

// The broadcast side of a block, value of row r at step i: the packed weights ([i][r], the conv
// form) or kTokenRows token rows of a Linear's input (row-major, the token-major form).
struct PackedRows {
  const float* p;
  float at(int r, int64_t i) const { return p[i * kGemmRows + r]; }
};
struct TokenRows {
  const float* row[kTokenRows];  // rows past the block's count repeat its last row (not stored)
  float at(int r, int64_t i) const { return row[r][i]; }
};

// Rows [0, rows) × columns [0, cols) of one R × C block (rows ≤ R, cols ≤ C): acc = bias +
// Σ_i a(r, i) · xb[i][c], summed in the order of i (each lane as the reference loops sum). The
// conv form's bias is per row and its GemmOutput applies before the store; the token form's bias
// is per column (output feature) and Linear applies its activation afterwards.
template <int R, int C, typename A, bool kTokenForm>
inline void micro_kernel(const A& a, const float* xb, int64_t k, const float* bias, int64_t rows,
                         int64_t cols, float* y, int64_t y_stride, const GemmOutput& out) {
  constexpr int V = C / 8;
  V8 acc[R][V];
  if (kTokenForm) {
    float b[C] = {};
    std::memcpy(b, bias, sizeof(float) * cols);
    for (int r = 0; r < R; ++r) {
      for (int v = 0; v < V; ++v) acc[r][v] = load8(b + 8 * v);
    }
  } else {
    for (int r = 0; r < R; ++r) {
      const float b = r < rows ? bias[r] : 0.0f;
      for (int v = 0; v < V; ++v) acc[r][v] = V8{} + b;
    }
  }
  for (int64_t i = 0; i < k; ++i, xb += C) {
    V8 xv[V];
    for (int v = 0; v < V; ++v) xv[v] = load8(xb + 8 * v);
    for (int r = 0; r < R; ++r) {
      const float av = a.at(r, i);
      for (int v = 0; v < V; ++v) acc[r][v] += av * xv[v];
    }
  }
  if constexpr (!kTokenForm) {
    const V8 floor = V8{} + out.floor;
    for (int r = 0; r < R; ++r) {
      for (int v = 0; v < V; ++v) {
        const V8 s = acc[r][v];
        acc[r][v] = out.scale * (s < floor ? floor : s) + out.shift;  // NaN stays NaN
      }
    }
  }
  if (cols == C) {
    for (int64_t r = 0; r < rows; ++r) {
      for (int v = 0; v < V; ++v) store8(y + r * y_stride + 8 * v, acc[r][v]);
    }
    return;
  }
  for (int64_t r = 0; r < rows; ++r) {
    float tail[C];
    for (int v = 0; v < V; ++v) store8(tail + 8 * v, acc[r][v]);
    std::memcpy(y + r * y_stride, tail, sizeof(float) * cols);
  }
}

// W [m, k] in blocks of `block` rows, [block][i][r % block], zero rows past m: the conv form's
// broadcast side (blocks of kGemmRows) and the token form's column panels (kTokenCols) alike.
inline int64_t blocked_index(int64_t r, int64_t i, int64_t k, int64_t block) {
  return (r / block * k + i) * block + r % block;
}

F32Matrix pack_blocks(const float* w, int64_t m, int64_t k, int64_t block) {
  F32Matrix out;
  out.rows = m;
  out.depth = k;
  out.packed.assign(static_cast<size_t>(round_up(m, block) * k), 0.0f);
  for (int64_t r = 0; r < m; ++r) {
    for (int64_t i = 0; i < k; ++i) out.packed[blocked_index(r, i, k, block)] = w[r * k + i];
  }
  return out;
}

}  // namespace

F32Matrix pack_f32_weights(const float* w, int64_t m, int64_t k) {
  return pack_blocks(w, m, k, kGemmRows);
}

int64_t packed_x_floats(int64_t k, int64_t n) { return round_up(n, kGemmCols) * k; }

void pack_x_row(const float* row, int64_t i, int64_t k, int64_t n, float* xp) {
  const int64_t full = n / kGemmCols * kGemmCols;
  float* dst = xp + i * kGemmCols;
  for (int64_t j0 = 0; j0 < full; j0 += kGemmCols, dst += k * kGemmCols) {
    for (int v = 0; v < kVectors; ++v) store8(dst + 8 * v, load8(row + j0 + 8 * v));
  }
  if (full < n) {
    std::memcpy(dst, row + full, sizeof(float) * (n - full));
    std::fill(dst + (n - full), dst + kGemmCols, 0.0f);
  }
}

void gemm_f32_packed(const F32Matrix& w, const float* xp, int64_t n, const float* bias, float* y,
                     int64_t y_stride, const GemmOutput& out) {
  const int64_t k = w.depth;
  // Row blocks outside, panels inside: a row block's weights (k · 16 bytes) stay in L1 while
  // they meet every panel of the packed X (k · n floats, in L2 for the callers' tiles).
  for (int64_t r0 = 0; r0 < w.rows; r0 += kGemmRows) {
    const float* wb = w.packed.data() + r0 * k;
    const int64_t rows = std::min(kGemmRows, w.rows - r0);
    for (int64_t j0 = 0; j0 < n; j0 += kGemmCols) {
      micro_kernel<kGemmRows, kGemmCols, PackedRows, false>(
          PackedRows{wb}, xp + j0 * k, k, bias + r0, rows, std::min(kGemmCols, n - j0),
          y + r0 * y_stride + j0, y_stride, out);
    }
  }
}

void gemm_f32(const F32Matrix& w, const float* x, int64_t x_stride, int64_t n, const float* bias,
              float* xp, float* y, int64_t y_stride, const GemmOutput& out) {
  // Row by row, so that X is read in order.
  for (int64_t i = 0; i < w.depth; ++i) pack_x_row(x + i * x_stride, i, w.depth, n, xp);
  gemm_f32_packed(w, xp, n, bias, y, y_stride, out);
}

F32Matrix pack_f32_transposed(const float* w, int64_t n, int64_t k) {
  return pack_blocks(w, n, k, kTokenCols);
}

void unpack_f32_transposed(const F32Matrix& wt, float* w) {
  const int64_t n = wt.rows, k = wt.depth;
  for (int64_t o = 0; o < n; ++o) {
    for (int64_t i = 0; i < k; ++i) w[o * k + i] = wt.packed[blocked_index(o, i, k, kTokenCols)];
  }
}

int64_t packed_transposed_floats(int64_t n, int64_t k) { return round_up(n, kTokenCols) * k; }

void pack_f32_transposed_to(const float* w, int64_t o_stride, int64_t i_stride, int64_t n,
                            int64_t k, float* packed) {
  const int64_t panels = round_up(n, kTokenCols) / kTokenCols;
  for (int64_t p = 0; p < panels; ++p) {
    const int64_t o0 = p * kTokenCols, cols = std::min(kTokenCols, n - o0);
    for (int64_t i = 0; i < k; ++i) {
      float* dst = packed + (p * k + i) * kTokenCols;
      for (int64_t c = 0; c < cols; ++c) dst[c] = w[(o0 + c) * o_stride + i * i_stride];
      for (int64_t c = cols; c < kTokenCols; ++c) dst[c] = 0.0f;
    }
  }
}

void gemm_f32_rows(const float* packed, int64_t n, int64_t k, const float* x, int64_t x_stride,
                   int64_t tokens, const float* bias, float* y, int64_t y_stride) {
  // Panels outside, token blocks inside: a panel (k · 64 bytes) stays in L1 while the block's
  // rows stream past it.
  for (int64_t j0 = 0; j0 < n; j0 += kTokenCols) {
    const float* panel = packed + j0 * k;
    const int64_t cols = std::min(kTokenCols, n - j0);
    for (int64_t t0 = 0; t0 < tokens; t0 += kTokenRows) {
      const int64_t rows = std::min(kTokenRows, tokens - t0);
      TokenRows a;
      for (int r = 0; r < kTokenRows; ++r) {
        a.row[r] = x + (t0 + std::min<int64_t>(r, rows - 1)) * x_stride;
      }
      micro_kernel<kTokenRows, kTokenCols, TokenRows, true>(
          a, panel, k, bias + j0, rows, cols, y + t0 * y_stride + j0, y_stride, GemmOutput{});
    }
  }
}

void gemm_f32_rows(const F32Matrix& wt, const float* x, int64_t tokens, const float* bias, float* y,
                   int64_t y_stride) {
  gemm_f32_rows(wt.packed.data(), wt.rows, wt.depth, x, wt.depth, tokens, bias, y, y_stride);
}

}  // namespace detail
}  // namespace jfd3
