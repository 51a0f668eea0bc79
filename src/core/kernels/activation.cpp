#include "jfd3/kernels/activation.h"

#include <Eigen/Core>
#include <unsupported/Eigen/SpecialFunctions>

namespace jfd3 {

// The same formulas as activate(), over a contiguous block with Eigen's vectorised exp for the
// logistic ones (scalar expf dominated the decoder's and the encoder's profiles, and glibc's
// expf takes a slow path for the large negative inputs SiLU sees) and its vectorised erf for GELU.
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
      // The exact erf form with Eigen's vectorised erf (a rational fit, a few ulp from
      // std::erf on [−4, 4] and ±1 outside). glibc's scalar erff took 2.6 ms on 168K values
      // (the encoder FFN's at 512×640), this 0.08 ms; the encoder 1.08× faster (1 thread).
      a = 0.5f * a * (1.0f + (a * 0.70710678118654752f).erf());
      return;
  }
}

}  // namespace jfd3
