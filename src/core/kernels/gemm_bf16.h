// The bf16 path of Conv2d's GEMMs (Precision::kBfloat16): Y[m, n] = W[m, k] · X[k, n] with W and
// X rounded to bfloat16 (round to nearest even) and the products summed in float32 by AVX512-BF16
// `vdpbf16ps`, which multiplies two pairs of bf16 per float lane: twice the float32 FMA rate on
// Zen 4 and half the bytes per operand (perf_notes.md §0). Internal to jfd3_core; test_gemm_bf16
// compares it with the float32 product, and the detector's AP with either path is in
// docs/performance.md.
//
// Layouts (k is padded to an even count with zeros, so a pair never straddles the end):
//   W: blocks of kRows rows, [block][pair p][row r] = (W[r, 2p], W[r, 2p+1]) as two bf16 in one
//      uint32 (low half first), zero rows past m: the micro-kernel broadcasts one uint32 per row.
//   X: packed per call into scratch as [column block of kCols][pair p][column], the same pairs.
//
// The token-major form for Linear (y[t, :] = Wᵀ x[t, :]) swaps the roles: the weights are the
// packed column side, Wᵀ as [column block of kCols][pair p][column] (packed once), and each block
// of token rows is converted to bf16 row by row on the stack, its pairs broadcast.
#pragma once

#include <cstdint>
#include <vector>

namespace jfd3 {
namespace detail {

// Whether this CPU runs vdpbf16ps (AVX512-BF16 with AVX512-BW/VL); false off x86-64.
bool cpu_has_bf16();

struct Bf16Matrix {
  Bf16Matrix() = default;
  Bf16Matrix(Bf16Matrix&&) = default;  // keeps the buffer, so the alignment offset stays right
  Bf16Matrix& operator=(Bf16Matrix&&) = default;
  Bf16Matrix(const Bf16Matrix&) = delete;  // a copy's buffer would be aligned differently

  int64_t rows = 0, depth = 0;  // m and k of the float matrix
  int64_t pair_count() const { return (depth + 1) / 2; }

  // The packed pairs, 64-byte aligned (the token-major form loads whole cache lines of them).
  const uint32_t* pairs() const { return storage.data() + offset; }
  uint32_t* pairs() { return storage.data() + offset; }
  void allocate(int64_t count);  // zero-filled

 private:
  std::vector<uint32_t> storage;
  int64_t offset = 0;
};

// W [m, k] row-major (row stride k).
Bf16Matrix pack_bf16_weights(const float* w, int64_t m, int64_t k);

// Floats of scratch gemm_bf16 needs for n columns of depth k.
int64_t gemm_bf16_scratch_floats(int64_t k, int64_t n);

// Y[0..m, 0..n) = W · X[0..k, 0..n), X and Y row-major with row strides; scratch from
// gemm_bf16_scratch_floats(k, n), 64-byte aligned. Only on a CPU where cpu_has_bf16().
void gemm_bf16(const Bf16Matrix& w, const float* x, int64_t x_stride, int64_t n, float* scratch,
               float* y, int64_t y_stride);

// The token-major form. W [n, k] row-major (a Linear's [out, in]) packed as the column side;
// rows = n (the output features), depth = k.
constexpr int64_t kMaxBf16RowsDepth = 1024;  // the stack block of token rows: 8 · 512 pairs
Bf16Matrix pack_bf16_transposed(const float* w, int64_t n, int64_t k);
// Y[t, o] = Σ_i X[t, i] · W[o, i] for t < tokens, o < n; X [tokens, k] and Y row-major with row
// strides k and y_stride; k ≤ kMaxBf16RowsDepth. No scratch: each block of rows is converted on
// the stack, so concurrent calls share nothing. Only on a CPU where cpu_has_bf16().
void gemm_bf16_rows(const Bf16Matrix& wt, const float* x, int64_t tokens, float* y,
                    int64_t y_stride);

}  // namespace detail
}  // namespace jfd3
