#include "jfd3/kernels/resize.h"

#include <algorithm>
#include <cmath>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

void check(ConstTensorView x, TensorView y, int64_t ho, int64_t wo, const char* where) {
  if (x.rank() != 3 || y.rank() != 3 || y.dim(0) != x.dim(0) || y.dim(1) != ho || y.dim(2) != wo) {
    throw Error(where, "input " + x.shape().str() + " and output " + y.shape().str() +
                           " do not match the resize factor");
  }
}

}  // namespace

void resize_nearest_down(ConstTensorView x, int factor, TensorView y, ThreadPool& pool) {
  const int64_t c = x.dim(0), h = x.dim(1), w = x.dim(2), f = factor;
  const int64_t ho = h / f, wo = w / f;
  check(x, y, ho, wo, "resize_nearest_down");
  pool.parallel_for(
      c * ho,
      [&](int64_t begin, int64_t end) {
        for (int64_t t = begin; t < end; ++t) {
          const int64_t ch = t / ho, i = t % ho;
          const float* src = x.data() + (ch * h + i * f) * w;
          float* dst = y.data() + t * wo;
          for (int64_t j = 0; j < wo; ++j) dst[j] = src[j * f];
        }
      },
      16);
}

void resize_nearest_up(ConstTensorView x, int factor, TensorView y, ThreadPool& pool) {
  const int64_t c = x.dim(0), h = x.dim(1), w = x.dim(2), f = factor;
  const int64_t wo = w * f;
  check(x, y, h * f, wo, "resize_nearest_up");
  // One task per input row: widen it into the first output row, then copy that row f − 1 times.
  pool.parallel_for(
      c * h,
      [&](int64_t begin, int64_t end) {
        for (int64_t t = begin; t < end; ++t) {
          const float* src = x.data() + t * w;
          float* dst = y.data() + t * f * wo;
          for (int64_t j = 0; j < w; ++j) std::fill(dst + j * f, dst + (j + 1) * f, src[j]);
          for (int64_t r = 1; r < f; ++r) std::copy(dst, dst + wo, dst + r * wo);
        }
      },
      16);
}

void add_nearest_up(ConstTensorView x, int factor, Act act, TensorView y, ThreadPool& pool) {
  const int64_t c = x.dim(0), h = x.dim(1), w = x.dim(2), f = factor;
  const int64_t wo = w * f;
  check(x, y, h * f, wo, "add_nearest_up");
  pool.parallel_for(
      c * h * f,
      [&](int64_t begin, int64_t end) {
        for (int64_t t = begin; t < end; ++t) {  // output row t of the [C·H·f, W·f] stack
          const float* src = x.data() + (t / f) * w;
          float* dst = y.data() + t * wo;
          if (f == 2) {  // the FDD's factor, spelled out so the compiler vectorises it
            for (int64_t j = 0; j < w; ++j) {
              dst[2 * j] += src[j];
              dst[2 * j + 1] += src[j];
            }
          } else {
            for (int64_t j = 0; j < w; ++j) {
              for (int64_t k = 0; k < f; ++k) dst[j * f + k] += src[j];
            }
          }
          activate_inplace(act, dst, wo);
        }
      },
      16);
}

void resize_nearest_ref(ConstTensorView x, float scale_factor, TensorView y) {
  const int64_t h = x.dim(1), w = x.dim(2), ho = y.dim(1), wo = y.dim(2);
  const float inv = 1.0f / scale_factor;
  for (int64_t ch = 0; ch < y.dim(0); ++ch) {
    for (int64_t i = 0; i < ho; ++i) {
      const int64_t si = std::min<int64_t>(static_cast<int64_t>(std::floor(i * inv)), h - 1);
      for (int64_t j = 0; j < wo; ++j) {
        const int64_t sj = std::min<int64_t>(static_cast<int64_t>(std::floor(j * inv)), w - 1);
        y[(ch * ho + i) * wo + j] = x[(ch * h + si) * w + sj];
      }
    }
  }
}

}  // namespace jfd3
