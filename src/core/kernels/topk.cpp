#include "jfd3/kernels/topk.h"

#include <algorithm>
#include <numeric>
#include <string>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

void check(int64_t n, int64_t k, const char* where) {
  if (n < 0 || k < 0 || k > n) {
    throw Error(where, "k = " + std::to_string(k) + " of n = " + std::to_string(n));
  }
}

}  // namespace

void topk(const float* values, int64_t n, int64_t k, int64_t* indices, int64_t* scratch) {
  check(n, k, "topk");
  if (k == 0) return;
  std::iota(scratch, scratch + n, int64_t{0});
  const auto before = [values](int64_t a, int64_t b) { return topk_before(values, a, b); };
  // Neither nth_element nor sort allocates (unlike stable_sort).
  if (k < n) std::nth_element(scratch, scratch + (k - 1), scratch + n, before);
  std::sort(scratch, scratch + k, before);
  std::copy(scratch, scratch + k, indices);
}

void topk_ref(const float* values, int64_t n, int64_t k, int64_t* indices) {
  check(n, k, "topk_ref");
  for (int64_t j = 0; j < k; ++j) {
    int64_t best = -1;
    for (int64_t i = 0; i < n; ++i) {
      if (j > 0 && !topk_before(values, indices[j - 1], i)) continue;  // already taken
      if (best < 0 || topk_before(values, i, best)) best = i;
    }
    indices[j] = best;
  }
}

}  // namespace jfd3
