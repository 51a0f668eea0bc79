#include "jfd3/kernels/elementwise.h"

namespace jfd3 {
namespace {

// Below this many elements a chunk costs more to hand to a thread than to compute.
constexpr int64_t kGrain = 1 << 14;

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

}  // namespace jfd3
