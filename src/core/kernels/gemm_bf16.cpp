#include "gemm_bf16.h"

#include <algorithm>
#include <cstring>

#if defined(__x86_64__)
#include <immintrin.h>
#define JFD3_BF16_TARGET __attribute__((target("avx512f,avx512bw,avx512vl,avx512bf16")))
#endif

namespace jfd3 {
namespace detail {
namespace {

// Register block of the micro-kernel: kRows rows × kCols columns = 8 × 2 zmm accumulators (16 of
// the 32 registers), so each pair of X vectors loaded feeds 16 dot products.
constexpr int64_t kRows = 8;
constexpr int64_t kCols = 32;

// float → bf16, round to nearest even (what vcvtne2ps2bf16 does); NaN stays a quiet NaN.
uint16_t to_bf16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, sizeof u);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<uint16_t>((u >> 16) | 0x40u);
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<uint16_t>(u >> 16);
}

// Elements i and i + 1 of a row of k floats as one bf16 pair, low half first; zero past k.
uint32_t bf16_pair(const float* row, int64_t i, int64_t k) {
  const uint32_t lo = to_bf16(row[i]), hi = i + 1 < k ? to_bf16(row[i + 1]) : 0u;
  return lo | (hi << 16);
}

int64_t round_up(int64_t v, int64_t to) { return (v + to - 1) / to * to; }

}  // namespace

void Bf16Matrix::allocate(int64_t count) {
  storage.assign(static_cast<size_t>(count + 15), 0u);
  const auto address = reinterpret_cast<uintptr_t>(storage.data());
  offset = static_cast<int64_t>(((64 - address % 64) % 64) / sizeof(uint32_t));
}

namespace {

// W [m, k] in blocks of `block` rows: [block][pair p][row r % block] = (W[r, 2p], W[r, 2p+1]),
// zero rows past m. The conv form broadcasts from blocks of kRows rows; the token-major form
// loads blocks of kCols rows (output features) as vectors.
Bf16Matrix pack_row_blocks(const float* w, int64_t m, int64_t k, int64_t block) {
  Bf16Matrix out;
  out.rows = m;
  out.depth = k;
  const int64_t kp = out.pair_count(), blocks = (m + block - 1) / block;
  out.allocate(blocks * kp * block);
  uint32_t* pairs = out.pairs();
  for (int64_t r = 0; r < m; ++r) {
    for (int64_t p = 0; p < kp; ++p) {
      pairs[((r / block) * kp + p) * block + r % block] = bf16_pair(w + r * k, 2 * p, k);
    }
  }
  return out;
}

}  // namespace

Bf16Matrix pack_bf16_weights(const float* w, int64_t m, int64_t k) {
  return pack_row_blocks(w, m, k, kRows);
}

Bf16Matrix pack_bf16_transposed(const float* w, int64_t n, int64_t k) {
  return pack_row_blocks(w, n, k, kCols);
}

int64_t gemm_bf16_scratch_floats(int64_t k, int64_t n) {
  return round_up(n, kCols) * ((k + 1) / 2);  // one uint32 (a bf16 pair) per float slot
}

#if defined(__x86_64__)

bool cpu_has_bf16() {
  return __builtin_cpu_supports("avx512bf16") && __builtin_cpu_supports("avx512bw") &&
         __builtin_cpu_supports("avx512vl");
}

namespace {

// Columns [j, j + 16) of rows 2p and 2p + 1 (zero past `cols` or past row k − 1) as 16 bf16
// pairs: vcvtne2ps2bf16 gives [row 2p's 16 | row 2p+1's 16], the permutation interleaves them.
JFD3_BF16_TARGET inline __m512i pair_vector(const float* r0, const float* r1, int64_t cols,
                                            __m512i interleave) {
  const __mmask16 mask = cols >= 16 ? __mmask16(0xffff) : __mmask16((1u << cols) - 1u);
  const __m512 a = _mm512_maskz_loadu_ps(mask, r0);
  const __m512 b = r1 != nullptr ? _mm512_maskz_loadu_ps(mask, r1) : _mm512_setzero_ps();
  return _mm512_permutexvar_epi16(interleave, (__m512i)_mm512_cvtne2ps_pbh(b, a));
}

JFD3_BF16_TARGET void pack_x(const float* x, int64_t x_stride, int64_t k, int64_t n, uint32_t* xp) {
  alignas(64) uint16_t order[32];
  for (int i = 0; i < 16; ++i) {
    order[2 * i] = static_cast<uint16_t>(i);
    order[2 * i + 1] = static_cast<uint16_t>(16 + i);
  }
  const __m512i interleave = _mm512_load_si512(order);
  const int64_t kp = (k + 1) / 2;
  for (int64_t j0 = 0; j0 < n; j0 += kCols) {
    const int64_t cols = std::min(kCols, n - j0);
    uint32_t* block = xp + (j0 / kCols) * kp * kCols;
    for (int64_t p = 0; p < kp; ++p) {
      const float* r0 = x + 2 * p * x_stride + j0;
      const float* r1 = 2 * p + 1 < k ? r0 + x_stride : nullptr;
      _mm512_store_si512(block + p * kCols, pair_vector(r0, r1, cols, interleave));
      const __m512i upper =
          cols > 16 ? pair_vector(r0 + 16, r1 ? r1 + 16 : nullptr, cols - 16, interleave)
                    : _mm512_setzero_si512();
      _mm512_store_si512(block + p * kCols + 16, upper);
    }
  }
}

// Y rows [0, rows) (rows ≤ kRows) × columns [0, cols) (cols ≤ kCols) of one block. The broadcast
// side's pair p of row r is wb[p · kRows + r] (packed weights) or, kRowMajor, wb[r · kp + p] (token
// rows converted as they are).
template <bool kRowMajor>
JFD3_BF16_TARGET void micro_kernel(const uint32_t* wb, const uint32_t* xb, int64_t kp, int64_t rows,
                                   int64_t cols, float* y, int64_t y_stride) {
  __m512 acc[kRows][2];
  for (int r = 0; r < kRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  for (int64_t p = 0; p < kp; ++p) {
    const __m512bh x0 = (__m512bh)_mm512_load_si512(xb + p * kCols);
    const __m512bh x1 = (__m512bh)_mm512_load_si512(xb + p * kCols + 16);
    for (int r = 0; r < kRows; ++r) {
      const uint32_t pair = kRowMajor ? wb[r * kp + p] : wb[p * kRows + r];
      const __m512bh wv = (__m512bh)_mm512_set1_epi32(static_cast<int>(pair));
      acc[r][0] = _mm512_dpbf16_ps(acc[r][0], x0, wv);
      acc[r][1] = _mm512_dpbf16_ps(acc[r][1], x1, wv);
    }
  }
  const __mmask16 m0 = cols >= 16 ? __mmask16(0xffff) : __mmask16((1u << cols) - 1u);
  const __mmask16 m1 = cols >= 32  ? __mmask16(0xffff)
                       : cols > 16 ? __mmask16((1u << (cols - 16)) - 1u)
                                   : __mmask16(0);
  for (int64_t r = 0; r < rows; ++r) {
    _mm512_mask_storeu_ps(y + r * y_stride, m0, acc[r][0]);
    _mm512_mask_storeu_ps(y + r * y_stride + 16, m1, acc[r][1]);
  }
}

}  // namespace

void gemm_bf16(const Bf16Matrix& w, const float* x, int64_t x_stride, int64_t n, float* scratch,
               float* y, int64_t y_stride) {
  uint32_t* xp = reinterpret_cast<uint32_t*>(scratch);
  const int64_t k = w.depth, kp = w.pair_count();
  pack_x(x, x_stride, k, n, xp);
  // Row blocks outside, column blocks inside: a row block's weights (kp · 32 bytes) stay in L1
  // while it meets every packed column block (n · k · 2 bytes, in L2 for the callers' tiles).
  for (int64_t r0 = 0; r0 < w.rows; r0 += kRows) {
    const uint32_t* wb = w.pairs() + (r0 / kRows) * kp * kRows;
    const int64_t rows = std::min(kRows, w.rows - r0);
    for (int64_t j0 = 0; j0 < n; j0 += kCols) {
      micro_kernel<false>(wb, xp + (j0 / kCols) * kp * kCols, kp, rows, std::min(kCols, n - j0),
                          y + r0 * y_stride + j0, y_stride);
    }
  }
}

JFD3_BF16_TARGET void gemm_bf16_rows(const Bf16Matrix& wt, const float* x, int64_t tokens, float* y,
                                     int64_t y_stride) {
  const int64_t k = wt.depth, kp = wt.pair_count(), n = wt.rows;
  // kRows token rows as bf16 pairs, row-major; rows past `tokens` stay zero.
  alignas(64) uint32_t block[kRows * (kMaxBf16RowsDepth / 2)];
  for (int64_t t0 = 0; t0 < tokens; t0 += kRows) {
    const int64_t rows = std::min(kRows, tokens - t0);
    for (int64_t r = 0; r < kRows; ++r) {
      uint32_t* dst = block + r * kp;
      if (r >= rows) {
        std::fill(dst, dst + kp, 0u);
        continue;
      }
      const float* src = x + (t0 + r) * k;
      int64_t i = 0;
      // 16 floats -> 16 bf16 = 8 pairs, low half first, as the packed weights.
      for (; i + 16 <= k; i += 16) {
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(dst + i / 2),
                            (__m256i)_mm512_cvtneps_pbh(_mm512_loadu_ps(src + i)));
      }
      for (; i < k; i += 2) dst[i / 2] = bf16_pair(src, i, k);
    }
    for (int64_t j0 = 0; j0 < n; j0 += kCols) {
      micro_kernel<true>(block, wt.pairs() + (j0 / kCols) * kp * kCols, kp, rows,
                         std::min(kCols, n - j0), y + t0 * y_stride + j0, y_stride);
    }
  }
}

#else  // not x86-64: no bf16 dot product; Conv2d never selects this path

bool cpu_has_bf16() { return false; }

void gemm_bf16(const Bf16Matrix&, const float*, int64_t, int64_t, float*, float*, int64_t) {}
void gemm_bf16_rows(const Bf16Matrix&, const float*, int64_t, float*, int64_t) {}

#endif

}  // namespace detail
}  // namespace jfd3
