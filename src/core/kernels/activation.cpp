#include "jfd3/kernels/activation.h"

#include <Eigen/Core>

namespace jfd3 {

// The same formulas as activate(), over a contiguous block with Eigen's vectorised exp for the
// logistic ones (scalar expf dominated the decoder's and the encoder's profiles, and glibc's
// expf takes a slow path for the large negative inputs SiLU sees).
void activate_inplace(Act act, float* x, int64_t n) {
  Eigen::Map<Eigen::ArrayXf> a(x, n);
  switch (act) {
    case Act::kNone:
      return;
    case Act::kReLU:
      a = a.max(0.0f);
      return;
    case Act::kSiLU:
      a = a * (1.0f + (-a).exp()).inverse();
      return;
    case Act::kSigmoid:
      a = (1.0f + (-a).exp()).inverse();
      return;
    case Act::kGELU:
      for (int64_t i = 0; i < n; ++i) x[i] = activate(Act::kGELU, x[i]);  // exact erf form
      return;
  }
}

}  // namespace jfd3
