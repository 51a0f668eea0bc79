#include "jfd3/kernels/elementwise.h"

#include <algorithm>

namespace jfd3 {
namespace {

// Below this many elements a chunk costs more to hand to a thread than to compute.
constexpr int64_t kGrain = 1 << 14;
// The transpose's tiles: 16 × 16 floats, a whole 64-byte line on each side's 16 rows.
constexpr int64_t kTile = 16;

}  // namespace

void add_inplace(TensorView y, ConstTensorView x, ThreadPool& pool) {
  pool.parallel_for(
      y.numel(),
      [&](int64_t b, int64_t e) {
        for (int64_t i = b; i < e; ++i) y[i] += x[i];
      },
      kGrain);
}

void multiply(ConstTensorView a, ConstTensorView b, TensorView y, ThreadPool& pool) {
  pool.parallel_for(
      y.numel(),
      [&](int64_t s, int64_t e) {
        for (int64_t i = s; i < e; ++i) y[i] = a[i] * b[i];
      },
      kGrain);
}

void transpose(const float* src, int64_t rows, int64_t cols, float* dst, ThreadPool& pool) {
  const int64_t col_tiles = (cols + kTile - 1) / kTile;
  pool.parallel_for(col_tiles, [&](int64_t b, int64_t e) {
    for (int64_t c0 = b * kTile; c0 < std::min(cols, e * kTile); c0 += kTile) {
      const int64_t c1 = std::min(cols, c0 + kTile);
      for (int64_t r0 = 0; r0 < rows; r0 += kTile) {
        const int64_t r1 = std::min(rows, r0 + kTile);
        for (int64_t r = r0; r < r1; ++r) {
          for (int64_t c = c0; c < c1; ++c) dst[c * rows + r] = src[r * cols + c];
        }
      }
    }
  });
}

}  // namespace jfd3
