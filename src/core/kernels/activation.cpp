#include "jfd3/kernels/activation.h"

namespace jfd3 {

void activate_inplace(Act act, float* x, int64_t n) {
  switch (act) {
    case Act::kNone: return;
    case Act::kReLU:
      for (int64_t i = 0; i < n; ++i) x[i] = x[i] > 0.0f ? x[i] : 0.0f;
      return;
    default:
      for (int64_t i = 0; i < n; ++i) x[i] = activate(act, x[i]);
      return;
  }
}

}  // namespace jfd3
