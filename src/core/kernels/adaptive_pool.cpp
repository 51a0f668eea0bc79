#include "jfd3/kernels/adaptive_pool.h"

#include "jfd3/error.h"

namespace jfd3 {

std::vector<PoolBin> adaptive_pool_bins(int64_t n, int64_t o) {
  std::vector<PoolBin> bins(o);
  for (int64_t i = 0; i < o; ++i) {
    bins[i].begin = (i * n) / o;              // floor
    bins[i].end = ((i + 1) * n + o - 1) / o;  // ceil
  }
  return bins;
}

void adaptive_avg_pool2d_ref(ConstTensorView x, int64_t o, TensorView y) {
  const int64_t c = x.dim(0), h = x.dim(1), w = x.dim(2);
  for (int64_t ch = 0; ch < c; ++ch) {
    for (int64_t i = 0; i < o; ++i) {
      const int64_t r0 = (i * h) / o, r1 = ((i + 1) * h + o - 1) / o;
      for (int64_t j = 0; j < o; ++j) {
        const int64_t s0 = (j * w) / o, s1 = ((j + 1) * w + o - 1) / o;
        float sum = 0.0f;
        for (int64_t r = r0; r < r1; ++r) {
          for (int64_t s = s0; s < s1; ++s) sum += x[(ch * h + r) * w + s];
        }
        y[(ch * o + i) * o + j] = sum / static_cast<float>((r1 - r0) * (s1 - s0));
      }
    }
  }
}

void AdaptiveAvgPool2d::prepare(const Shape& input) {
  if (input.rank != 3 || input[1] < o_ || input[2] < o_ || o_ < 1) {
    throw Error("AdaptiveAvgPool2d", "input " + input.str() + " is smaller than the output " +
                                         std::to_string(o_) + "x" + std::to_string(o_));
  }
  prepared_ = input;
  rows_ = adaptive_pool_bins(input[1], o_);
  cols_ = adaptive_pool_bins(input[2], o_);
}

void AdaptiveAvgPool2d::forward(ConstTensorView x, TensorView y, ThreadPool& pool) const {
  if (x.shape() != prepared_ || y.shape() != Shape{prepared_[0], o_, o_}) {
    throw Error("AdaptiveAvgPool2d", "input " + x.shape().str() + " / output " + y.shape().str() +
                                         " but prepared for " + prepared_.str());
  }
  const int64_t h = prepared_[1], w = prepared_[2];
  // One task per (channel, output row); the inner sums run along contiguous input rows.
  pool.parallel_for(
      prepared_[0] * o_,
      [&](int64_t begin, int64_t end) {
        for (int64_t t = begin; t < end; ++t) {
          const int64_t ch = t / o_, i = t % o_;
          const PoolBin& rb = rows_[i];
          float* out = y.data() + t * o_;
          for (int64_t j = 0; j < o_; ++j) {
            const PoolBin& cb = cols_[j];
            float sum = 0.0f;
            for (int64_t r = rb.begin; r < rb.end; ++r) {
              const float* xr = x.data() + (ch * h + r) * w;
              for (int64_t s = cb.begin; s < cb.end; ++s) sum += xr[s];
            }
            out[j] = sum / static_cast<float>((rb.end - rb.begin) * (cb.end - cb.begin));
          }
        }
      },
      4);
}

}  // namespace jfd3
