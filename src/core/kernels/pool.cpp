#include "jfd3/kernels/pool.h"

#include <algorithm>
#include <limits>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

int64_t pooled_size(int64_t padded, const MaxPool2dParams& p) {
  if (!p.ceil_mode) return (padded - p.kernel) / p.stride + 1;
  int64_t n = (padded - p.kernel + p.stride - 1) / p.stride + 1;
  if ((n - 1) * p.stride >= padded) --n;  // the last window must start inside the map
  return n;
}

}  // namespace

Shape maxpool2d_output_shape(const Shape& in, const MaxPool2dParams& p) {
  const int64_t hp = in[1] + p.pad_top + p.pad_bottom, wp = in[2] + p.pad_left + p.pad_right;
  if (in.rank != 3 || p.kernel < 1 || p.stride < 1 || p.pad_top < 0 || p.pad_left < 0 ||
      p.pad_bottom < 0 || p.pad_right < 0 || hp < p.kernel || wp < p.kernel) {
    throw Error("maxpool2d", "input " + in.str() + " does not fit kernel " +
                                 std::to_string(p.kernel) + " with the given padding");
  }
  return Shape{in[0], pooled_size(hp, p), pooled_size(wp, p)};
}

void maxpool2d_ref(ConstTensorView x, const MaxPool2dParams& p, TensorView y) {
  const int64_t h = x.dim(1), w = x.dim(2), ho = y.dim(1), wo = y.dim(2);
  const int64_t hp = h + p.pad_top + p.pad_bottom, wp = w + p.pad_left + p.pad_right;
  for (int64_t c = 0; c < x.dim(0); ++c) {
    for (int64_t i = 0; i < ho; ++i) {
      for (int64_t j = 0; j < wo; ++j) {
        float m = -std::numeric_limits<float>::infinity();
        for (int a = 0; a < p.kernel; ++a) {
          for (int b = 0; b < p.kernel; ++b) {
            const int64_t pr = i * p.stride + a, pc = j * p.stride + b;  // padded coordinates
            if (pr >= hp || pc >= wp) continue;
            const int64_t r = pr - p.pad_top, q = pc - p.pad_left;
            const float v = (r >= 0 && r < h && q >= 0 && q < w) ? x[(c * h + r) * w + q] : 0.0f;
            m = std::max(m, v);
          }
        }
        y[(c * ho + i) * wo + j] = m;
      }
    }
  }
}

void maxpool2d(ConstTensorView x, const MaxPool2dParams& p, TensorView y, ThreadPool& pool) {
  const Shape out = maxpool2d_output_shape(x.shape(), p);
  if (y.shape() != out) {
    throw Error("maxpool2d", "output view " + y.shape().str() + ", expected " + out.str());
  }
  const int64_t h = x.dim(1), w = x.dim(2), ho = out[1], wo = out[2];
  const int64_t hp = h + p.pad_top + p.pad_bottom, wp = w + p.pad_left + p.pad_right;
  const int64_t s = p.stride;
  // One task per (channel, output row): fold the window's rows into the output row, one kernel
  // column at a time, splitting columns into the left pad, the interior and the right pad.
  pool.parallel_for(
      x.dim(0) * ho,
      [&](int64_t begin, int64_t end) {
        for (int64_t t = begin; t < end; ++t) {
          const int64_t c = t / ho, i = t % ho;
          float* m = y.data() + t * wo;
          std::fill(m, m + wo, -std::numeric_limits<float>::infinity());
          for (int a = 0; a < p.kernel; ++a) {
            const int64_t pr = i * s + a;
            if (pr >= hp) break;
            const int64_t r = pr - p.pad_top;
            if (r < 0 || r >= h) {
              // A padded row: zeros under every window (each window starts inside the padded map).
              for (int64_t j = 0; j < wo; ++j) m[j] = std::max(m[j], 0.0f);
              continue;
            }
            const float* xr = x.data() + (c * h + r) * w;
            for (int b = 0; b < p.kernel; ++b) {
              const int64_t off = b - p.pad_left;  // input column = j·s + off
              const int64_t j0 = std::min<int64_t>(wo, off >= 0 ? 0 : (-off + s - 1) / s);
              const int64_t j1 = std::max<int64_t>(
                  j0, std::min<int64_t>(wo, w - 1 - off < 0 ? 0 : (w - 1 - off) / s + 1));
              for (int64_t j = 0; j < j0; ++j) m[j] = std::max(m[j], 0.0f);
              if (s == 1) {  // the stem's pool: contiguous, so the compiler vectorises it
                const float* xo = xr + off;
                for (int64_t j = j0; j < j1; ++j) m[j] = std::max(m[j], xo[j]);
              } else {
                for (int64_t j = j0; j < j1; ++j) m[j] = std::max(m[j], xr[j * s + off]);
              }
              for (int64_t j = j1; j < wo && j * s + b < wp; ++j) m[j] = std::max(m[j], 0.0f);
            }
          }
        }
      },
      8);
}

}  // namespace jfd3
