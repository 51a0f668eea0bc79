#include "gemm_f32.h"

#include <algorithm>
#include <cstring>

#include "vec8.h"

namespace jfd3 {
namespace detail {
namespace {

constexpr int kVectors = kGemmCols / 8;
static_assert(kGemmCols % 8 == 0, "panels are whole vectors");
// The register block: kGemmRows · kVectors accumulators, kVectors loads of X and one broadcast
// of W take the 16 AVX registers exactly.
static_assert(kGemmRows * kVectors + kVectors + 1 <= 16, "the block must fit the registers");

int64_t round_up(int64_t v, int64_t to) { return (v + to - 1) / to * to; }

// Rows [0, rows) × columns [0, cols) of one block (rows ≤ kGemmRows, cols ≤ kGemmCols):
// acc = bias + Σ_i w[i][r] · x[i][c], summed in the order of i (each lane as conv2d_ref sums).
inline void micro_kernel(const float* wb, const float* xb, int64_t k, const float* bias,
                         int64_t rows, int64_t cols, float* y, int64_t y_stride) {
  V8 acc[kGemmRows][kVectors];
  for (int r = 0; r < kGemmRows; ++r) {
    const float b = r < rows ? bias[r] : 0.0f;
    for (int v = 0; v < kVectors; ++v) acc[r][v] = V8{} + b;
  }
  for (int64_t i = 0; i < k; ++i, wb += kGemmRows, xb += kGemmCols) {
    V8 xv[kVectors];
    for (int v = 0; v < kVectors; ++v) xv[v] = load8(xb + 8 * v);
    for (int r = 0; r < kGemmRows; ++r) {
      const float wv = wb[r];
      for (int v = 0; v < kVectors; ++v) acc[r][v] += wv * xv[v];
    }
  }
  if (cols == kGemmCols) {
    for (int64_t r = 0; r < rows; ++r) {
      for (int v = 0; v < kVectors; ++v) store8(y + r * y_stride + 8 * v, acc[r][v]);
    }
    return;
  }
  for (int64_t r = 0; r < rows; ++r) {
    float tail[kGemmCols];
    for (int v = 0; v < kVectors; ++v) store8(tail + 8 * v, acc[r][v]);
    std::memcpy(y + r * y_stride, tail, sizeof(float) * cols);
  }
}

}  // namespace

F32Matrix pack_f32_weights(const float* w, int64_t m, int64_t k) {
  F32Matrix out;
  out.rows = m;
  out.depth = k;
  out.packed.assign(static_cast<size_t>(round_up(m, kGemmRows) * k), 0.0f);
  for (int64_t r = 0; r < m; ++r) {
    float* block = out.packed.data() + (r / kGemmRows) * k * kGemmRows + r % kGemmRows;
    for (int64_t i = 0; i < k; ++i) block[i * kGemmRows] = w[r * k + i];
  }
  return out;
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
                     int64_t y_stride) {
  const int64_t k = w.depth;
  // Row blocks outside, panels inside: a row block's weights (k · 16 bytes) stay in L1 while
  // they meet every panel of the packed X (k · n floats, in L2 for the callers' tiles).
  for (int64_t r0 = 0; r0 < w.rows; r0 += kGemmRows) {
    const float* wb = w.packed.data() + r0 * k;
    const int64_t rows = std::min(kGemmRows, w.rows - r0);
    for (int64_t j0 = 0; j0 < n; j0 += kGemmCols) {
      micro_kernel(wb, xp + j0 * k, k, bias + r0, rows, std::min(kGemmCols, n - j0),
                   y + r0 * y_stride + j0, y_stride);
    }
  }
}

void gemm_f32(const F32Matrix& w, const float* x, int64_t x_stride, int64_t n, const float* bias,
              float* xp, float* y, int64_t y_stride) {
  // Row by row, so that X is read in order.
  for (int64_t i = 0; i < w.depth; ++i) pack_x_row(x + i * x_stride, i, w.depth, n, xp);
  gemm_f32_packed(w, xp, n, bias, y, y_stride);
}

}  // namespace detail
}  // namespace jfd3
