#include "jfd3/kernels/neighborhood_attention.h"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>

#include "jfd3/error.h"
#include "vec8.h"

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

// exp_range's formula on eight lanes, for x in [−87, 0] (a soft-max's shifted logits), for
// kernels that keep their values in registers. Written out twice on purpose: exp_range built on
// this (two vectors per step, a padded tail) ran exp_inplace 12 % slower than the compiler's own
// vectorisation of the scalar loop (300 floats, 1 thread).
inline detail::V8 exp8(detail::V8 x) {
  typedef int32_t I8 __attribute__((vector_size(32)));
  const detail::V8 t = x * 1.44269504088896341f + 12582912.0f;
  const detail::V8 nf = t - 12582912.0f;
  detail::V8 r = x - nf * 0.693359375f;
  r = r + nf * 2.12194440e-4f;
  detail::V8 p = detail::V8{} + 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  I8 bits;
  std::memcpy(&bits, &t, sizeof bits);
  const I8 e = (bits - 0x4B400000 + 127) << 23;
  detail::V8 scale;
  std::memcpy(&scale, &e, sizeof scale);
  return p * scale;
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

void na2d_row_affine(const NaWindows& win, const float* rpb, int64_t i, const float* u0,
                     const float* u1, const float* base, const float* c0, const float* c1,
                     const float* value, float* out) {
  using detail::load8;
  using detail::store8;
  using detail::V8;
  const int k = win.kernel_size, ns = (k - 1) / 2, span = 2 * k - 1;
  const int64_t h = win.height, w = win.width, kk = k * k, hw = h * w;
  const int64_t si = win.row_start[i], j0 = win.interior_begin, j1 = win.interior_end;
  const int32_t* sj = win.col_start.data();
  const float* v0 = value;
  const float* v1 = value + hw;
  float* o0 = out + i * w;
  float* o1 = out + hw + i * w;
  const float* rrow = rpb + (k - 1 + si - i) * span;  // kernel row a at rrow + a·span

  // A column the interior blocks do not cover: its window start and bias per column.
  auto column = [&](int64_t c) {
    float l[kMaxNaTaps];
    float mx = -INFINITY;
    for (int a = 0; a < k; ++a) {
      for (int b = 0; b < k; ++b) {
        const int t = a * k + b;
        l[t] = base[t] + u0[c] * c0[t] + u1[c] * c1[t] + rrow[a * span + k - 1 + sj[c] - c + b];
        mx = std::max(mx, l[t]);
      }
    }
    for (int t = 0; t < kk; ++t) l[t] = std::max(l[t] - mx, -87.0f);
    exp_range(l, kk);
    float sum = 0.0f, acc0 = 0.0f, acc1 = 0.0f;
    for (int a = 0; a < k; ++a) {
      const int64_t at = (si + a) * w + sj[c];
      for (int b = 0; b < k; ++b) {
        const float e = l[a * k + b];
        sum += e;
        acc0 += e * v0[at + b];
        acc1 += e * v1[at + b];
      }
    }
    o0[c] = acc0 / sum;
    o1[c] = acc1 / sum;
  };

  // Interior columns in blocks of 16 (the last overlapping its neighbour: the same sums again).
  // Their bias is one value per tap, folded into the logits' constant part.
  if (j1 - j0 >= 16) {
    float cst[kMaxNaTaps];
    for (int a = 0; a < k; ++a) {
      for (int b = 0; b < k; ++b) cst[a * k + b] = base[a * k + b] + rrow[a * span + ns + b];
    }
    alignas(32) float l[kMaxNaTaps][16];
    for (int64_t jb = j0; jb < j1; jb += 16) {
      const int64_t j = std::min(jb, j1 - 16);
      const V8 x0a = load8(u0 + j), x0b = load8(u0 + j + 8);
      const V8 x1a = load8(u1 + j), x1b = load8(u1 + j + 8);
      V8 ma = V8{} - INFINITY, mb = ma;
      for (int t = 0; t < kk; ++t) {
        const V8 la = cst[t] + x0a * c0[t] + x1a * c1[t];
        const V8 lb = cst[t] + x0b * c0[t] + x1b * c1[t];
        store8(l[t], la);
        store8(l[t] + 8, lb);
        ma = la > ma ? la : ma;
        mb = lb > mb ? lb : mb;
      }
      const V8 floor = V8{} - 87.0f;
      V8 sa{}, sb{}, a0a{}, a0b{}, a1a{}, a1b{};
      for (int a = 0; a < k; ++a) {
        const float* r0 = v0 + (si + a) * w + j - ns;
        const float* r1 = v1 + (si + a) * w + j - ns;
        for (int b = 0; b < k; ++b) {
          V8 da = load8(l[a * k + b]) - ma, db = load8(l[a * k + b] + 8) - mb;
          const V8 ea = exp8(da < floor ? floor : da), eb = exp8(db < floor ? floor : db);
          sa += ea;
          sb += eb;
          a0a += ea * load8(r0 + b);
          a0b += eb * load8(r0 + b + 8);
          a1a += ea * load8(r1 + b);
          a1b += eb * load8(r1 + b + 8);
        }
      }
      store8(o0 + j, a0a / sa);
      store8(o0 + j + 8, a0b / sb);
      store8(o1 + j, a1a / sa);
      store8(o1 + j + 8, a1b / sb);
    }
  } else {
    for (int64_t c = j0; c < j1; ++c) column(c);
  }
  for (int64_t c = 0; c < j0; ++c) column(c);
  for (int64_t c = j1; c < w; ++c) column(c);
}

}  // namespace jfd3
