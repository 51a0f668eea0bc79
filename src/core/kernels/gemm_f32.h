// The float32 GEMM of Conv2d's 1×1 and im2col paths and of Linear: Y[m, n] = W[m, k] · X[k, n] +
// bias[m], X and Y row-major with row strides. Internal to jfd3_core; test_conv compares the convs
// that take it (row and column remainders of the register block, several tiles) with conv2d_ref,
// test_linear_norm the linears (the token form below) with linear_ref.
//
// Why not Eigen's (which these replaced: 1.04–1.31× faster on the model's 1×1 shapes at 1 thread,
// docs/performance.md "Session 8"): Eigen repacks W on every call and zero-fills Y before the
// product; here W is packed once (Conv2d::prepare, make_linear), the accumulators start from the
// bias, ReLU and LAB are applied before the store, and X is packed per call into column panels
// read strictly in order (X's rows lie a whole map apart, often a multiple of 4 KiB, so reading K
// of them side by side thrashes one L1 set; an unpacked kernel tried in session 7 was slower than
// Eigen for that reason).
//
// Layouts:
//   W: blocks of kGemmRows rows, [block][i][r] = W[block·kGemmRows + r, i], zero rows past m: the
//      micro-kernel broadcasts one float per row and step i.
//   X: packed per call into scratch as [panel of kGemmCols columns][i][column], zero past n.
#pragma once

#include <cmath>
#include <cstdint>
#include <vector>

namespace jfd3 {
namespace detail {

constexpr int64_t kGemmRows = 4;   // rows of W (output channels) per micro-kernel
constexpr int64_t kGemmCols = 24;  // columns of X (pixels) per micro-kernel: three vectors of 8
// The token form's block: 6 token rows × 16 output features, which divide the model's token
// counts per thread (150) and widths (128, 256, 288, 512) where 24 would leave a third of a panel
// empty at 128.
constexpr int64_t kTokenRows = 6;
constexpr int64_t kTokenCols = 16;

struct F32Matrix {
  int64_t rows = 0, depth = 0;  // m and k
  std::vector<float> packed;    // (m rounded up to the block: kGemmRows or kTokenCols) · k floats
};

// W [m, k] row-major (row stride k).
F32Matrix pack_f32_weights(const float* w, int64_t m, int64_t k);

// What the conv form does to each sum before storing it: y = scale·max(sum, floor) + shift, i.e.
// ReLU (floor 0) or none (floor −∞) followed by HGNetv2's LAB, in the registers: the backbone's
// convs need no second pass over their output. Other activations run after the GEMM.
struct GemmOutput {
  float floor = -INFINITY;
  float scale = 1.0f, shift = 0.0f;
};

// Floats of a packed X of depth k and n columns.
int64_t packed_x_floats(int64_t k, int64_t n);

// Row i (n floats) of an X of depth k into its packed panels xp: im2col packs each row as it makes
// it, so the column matrix never exists unpacked.
void pack_x_row(const float* row, int64_t i, int64_t k, int64_t n, float* xp);

// Y[0..m, 0..n) = W · X + bias from X's packed panels (all k rows packed), Y row-major with row
// stride y_stride. Keep k · n to an L2 (kGemmTileFloats) per call.
void gemm_f32_packed(const F32Matrix& w, const float* xp, int64_t n, const float* bias, float* y,
                     int64_t y_stride, const GemmOutput& out = {});

// The packed X per call that stays in a 512 KiB L2 next to the row block's weights and Y's tile.
constexpr int64_t kGemmTileFloats = 65536;

// Y = W · X[0..k, 0..n) + bias with X row-major (row stride x_stride): packs X into xp
// (packed_x_floats(k, n) floats), then gemm_f32_packed.
void gemm_f32(const F32Matrix& w, const float* x, int64_t x_stride, int64_t n, const float* bias,
              float* xp, float* y, int64_t y_stride, const GemmOutput& out = {});

// The token-major form for Linear (y[t, :] = W · x[t, :] + b) swaps the roles: W [n, k] (a
// Linear's [out, in]) is the packed column side, [panel of kTokenCols outputs][i][output], zero
// past n (rows = n, depth = k), and kTokenRows token rows at a time are broadcast as they lie.
F32Matrix pack_f32_transposed(const float* w, int64_t n, int64_t k);
// W [n, k] back from its packed form (at load: slicing and stacking linears, the reference loop).
void unpack_f32_transposed(const F32Matrix& wt, float* w);
// Y[t, o] = bias[o] + Σ_i X[t, i] · W[o, i] for t < tokens, o < n; X [tokens, k] row-major (row
// stride k), Y with row stride y_stride. No scratch, so concurrent calls share nothing.
void gemm_f32_rows(const F32Matrix& wt, const float* x, int64_t tokens, const float* bias, float* y,
                   int64_t y_stride);

// The same product on a token-form packing made per call into caller storage (the attention's
// keys and values, packed once per head and call): W [n, k], W[o, i] at w[o·o_stride +
// i·i_stride], into `packed` (packed_transposed_floats(n, k) floats, zero past n); then
// Y = X · Wᵀ + bias with X's rows x_stride apart and bias n floats.
int64_t packed_transposed_floats(int64_t n, int64_t k);
void pack_f32_transposed_to(const float* w, int64_t o_stride, int64_t i_stride, int64_t n,
                            int64_t k, float* packed);
void gemm_f32_rows(const float* packed, int64_t n, int64_t k, const float* x, int64_t x_stride,
                   int64_t tokens, const float* bias, float* y, int64_t y_stride);

}  // namespace detail
}  // namespace jfd3
