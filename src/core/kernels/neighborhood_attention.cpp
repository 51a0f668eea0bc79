#include "jfd3/kernels/neighborhood_attention.h"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

using Array = Eigen::Array<float, Eigen::Dynamic, 1>;

// exp(x) for x in [−87, 88], in place. Eigen 3.4's pexp ends in pldexp's chain of four dependent
// multiplies (full-range scaling); this branch-free form auto-vectorises and made the NA kernel
// 1.3× (AVX2) to 2× (SSE2) faster, with ≤ 1e-7 relative error:
//   n = round(x/ln2) (the 1.5·2²³ trick leaves n in the low mantissa bits), r = x − n·ln2 in two
//   Cody–Waite steps, exp(r) by its degree-6 minimax polynomial (Cephes expf), times 2ⁿ built from
//   the exponent bits.
void exp_range(float* v, int64_t n) {
  for (int64_t j = 0; j < n; ++j) {
    const float x = v[j];
    const float t = x * 1.44269504088896341f + 12582912.0f;
    const float nf = t - 12582912.0f;
    float r = x - nf * 0.693359375f;
    r = r + nf * 2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    int32_t bits;
    std::memcpy(&bits, &t, sizeof bits);
    const int32_t e = (bits - 0x4B400000 + 127) << 23;
    float scale;
    std::memcpy(&scale, &e, sizeof scale);
    v[j] = p * scale;
  }
}

}  // namespace

void exp_inplace(float* x, int64_t n) {
  Eigen::Map<Array> v(x, n);
  v = v.max(-87.0f).min(88.0f);  // exp(−87) ≈ 1.6e-38 is still normal; exp(88) < FLT_MAX
  exp_range(x, n);
}

void NaWindows::prepare(int k, int64_t h, int64_t w) {
  if (k < 1 || k % 2 == 0 || h < k || w < k) {
    throw Error("NaWindows", "neighbourhood attention with K=" + std::to_string(k) +
                                 " needs an odd K and a map of at least KxK, got " +
                                 std::to_string(h) + "x" + std::to_string(w));
  }
  const int ns = (k - 1) / 2;
  kernel_size = k;
  height = h;
  width = w;
  row_start.resize(h);
  col_start.resize(w);
  for (int64_t i = 0; i < h; ++i)
    row_start[i] = static_cast<int32_t>(std::clamp<int64_t>(i - ns, 0, h - k));
  for (int64_t j = 0; j < w; ++j)
    col_start[j] = static_cast<int32_t>(std::clamp<int64_t>(j - ns, 0, w - k));
  interior_begin = ns;
  interior_end = w - ns;
}

void na2d_ref(ConstTensorView logits, ConstTensorView rpb, ConstTensorView value, int k,
              TensorView out) {
  const int64_t g_count = logits.dim(0), h = logits.dim(1), w = logits.dim(2), kk = k * k;
  const int64_t d_count = value.dim(0) / g_count, span = 2 * k - 1, ns = (k - 1) / 2;
  std::vector<float> p(kk);
  for (int64_t g = 0; g < g_count; ++g) {
    for (int64_t i = 0; i < h; ++i) {
      const int64_t si = std::clamp<int64_t>(i - ns, 0, h - k);
      for (int64_t j = 0; j < w; ++j) {
        const int64_t sj = std::clamp<int64_t>(j - ns, 0, w - k);
        float mx = -INFINITY;
        for (int64_t a = 0; a < k; ++a) {
          for (int64_t b = 0; b < k; ++b) {
            const int64_t dr = (k - 1) + (si + a) - i, dc = (k - 1) + (sj + b) - j;
            p[a * k + b] =
                logits[((g * h + i) * w + j) * kk + a * k + b] + rpb[(g * span + dr) * span + dc];
            mx = std::max(mx, p[a * k + b]);
          }
        }
        float sum = 0.0f;
        for (int64_t t = 0; t < kk; ++t) sum += (p[t] = std::exp(p[t] - mx));
        for (int64_t d = 0; d < d_count; ++d) {
          const int64_t c = g * d_count + d;
          float acc = 0.0f;
          for (int64_t a = 0; a < k; ++a) {
            for (int64_t b = 0; b < k; ++b) {
              acc += p[a * k + b] / sum * value[(c * h + si + a) * w + sj + b];
            }
          }
          out[(c * h + i) * w + j] = acc;
        }
      }
    }
  }
}

// Columns per register block of the weighted sum (two AVX registers).
constexpr int64_t kBlock = 16;

void na2d_row(const NaWindows& win, const float* rpb, int64_t i, float* logits, int64_t tap_stride,
              const float* value, int64_t d, float* out) {
  const int k = win.kernel_size, ns = (k - 1) / 2, span = 2 * k - 1;
  const int64_t h = win.height, w = win.width, kk = k * k;
  const int64_t si = win.row_start[i], j0 = win.interior_begin, j1 = win.interior_end;
  const int32_t* sj = win.col_start.data();

  // Relative position bias: interior columns share one value per tap.
  for (int a = 0; a < k; ++a) {
    const float* rrow = rpb + (k - 1 + si + a - i) * span;
    for (int b = 0; b < k; ++b) {
      float* l = logits + (a * k + b) * tap_stride;
      for (int64_t j = 0; j < j0; ++j) l[j] += rrow[k - 1 + sj[j] - j + b];
      const float bias = rrow[ns + b];
      for (int64_t j = j0; j < j1; ++j) l[j] += bias;
      for (int64_t j = j1; j < w; ++j) l[j] += rrow[k - 1 + sj[j] - j + b];
    }
  }

  // Soft-max over the taps of each column, columns in chunks so max and sum stay on the stack.
  constexpr int64_t kChunk = 64;
  for (int64_t c0 = 0; c0 < w; c0 += kChunk) {
    const int64_t n = std::min(kChunk, w - c0);
    alignas(64) float mx_buf[kChunk];
    alignas(64) float sum_buf[kChunk];
    alignas(64) float e_buf[kChunk];
    Eigen::Map<Array> mx(mx_buf, n), sum(sum_buf, n), e(e_buf, n);
    mx = Eigen::Map<const Array>(logits + c0, n);
    for (int64_t t = 1; t < kk; ++t) {
      mx = mx.max(Eigen::Map<const Array>(logits + t * tap_stride + c0, n));
    }
    sum.setZero();
    for (int64_t t = 0; t < kk; ++t) {
      Eigen::Map<Array> l(logits + t * tap_stride + c0, n);
      e = (l - mx).max(-87.0f);  // ≤ 0 by construction
      exp_range(e_buf, n);
      l = e;
      sum += e;
    }
    sum = sum.inverse();
    for (int64_t t = 0; t < kk; ++t) Eigen::Map<Array>(logits + t * tap_stride + c0, n) *= sum;
  }

  // Weighted sum of the window's values. Interior columns go in blocks of kBlock whose sums stay
  // in registers over all K·K taps, each tap reading a contiguous value row (sj + b = j − NS + b);
  // the border columns (and a map narrower than one block) gather through their window starts.
  using Block = Eigen::Array<float, kBlock, 1>;
  for (int64_t dd = 0; dd < d; ++dd) {
    const float* v = value + dd * h * w;
    float* o = out + dd * h * w + i * w;
    for (int64_t jb = j0; jb < j1; jb += kBlock) {
      if (j1 - j0 < kBlock) break;
      const int64_t j = std::min(jb, j1 - kBlock);  // the last block overlaps its neighbour
      Block acc = Block::Zero();
      for (int a = 0; a < k; ++a) {
        const float* vr = v + (si + a) * w + j - ns;
        for (int b = 0; b < k; ++b) {
          acc += Eigen::Map<const Block>(logits + (a * k + b) * tap_stride + j) *
                 Eigen::Map<const Block>(vr + b);
        }
      }
      Eigen::Map<Block>(o + j) = acc;
    }
    auto gather = [&](int64_t c) {
      float acc = 0.0f;
      for (int a = 0; a < k; ++a) {
        const float* vr = v + (si + a) * w + sj[c];
        for (int b = 0; b < k; ++b) acc += logits[(a * k + b) * tap_stride + c] * vr[b];
      }
      o[c] = acc;
    };
    for (int64_t c = 0; c < j0; ++c) gather(c);
    if (j1 - j0 < kBlock) {
      for (int64_t c = j0; c < j1; ++c) gather(c);
    }
    for (int64_t c = j1; c < w; ++c) gather(c);
  }
}

void na2d(const NaWindows& win, TensorView logits, ConstTensorView rpb, ConstTensorView value,
          TensorView out, ThreadPool& pool) {
  const int k = win.kernel_size;
  const int64_t g_count = rpb.dim(0), h = win.height, w = win.width, hw = h * w, kk = k * k;
  const int64_t d = value.dim(0) / g_count;
  if (logits.shape() != Shape{g_count, kk, h, w} ||
      rpb.shape() != Shape{g_count, 2 * k - 1, 2 * k - 1} ||
      value.shape() != Shape{g_count * d, h, w} || out.shape() != value.shape()) {
    throw Error("na2d", "logits " + logits.shape().str() + ", rpb " + rpb.shape().str() +
                            ", value " + value.shape().str() + ", out " + out.shape().str() +
                            " do not fit K=" + std::to_string(k) + " on " + std::to_string(h) +
                            "x" + std::to_string(w));
  }
  pool.parallel_for(
      g_count * h,
      [&](int64_t begin, int64_t end) {
        for (int64_t t = begin; t < end; ++t) {
          const int64_t g = t / h, i = t % h;
          na2d_row(win, rpb.data() + g * (2 * k - 1) * (2 * k - 1), i,
                   logits.data() + g * kk * hw + i * w, hw, value.data() + g * d * hw, d,
                   out.data() + g * d * hw);
        }
      },
      2);
}

}  // namespace jfd3
