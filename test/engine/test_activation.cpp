// activate_inplace (the vectorised forms the convs and linears run) against activate(), the
// scalar formulas of jfd3_spec.md §0, over the range the model's tensors span and its edges.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "jfd3/kernels/activation.h"

namespace {

using namespace jfd3;

// Normal values, wide enough to reach the tails where erf and exp saturate, hand-picked edges,
// and a length that is not a multiple of any vector width.
std::vector<float> inputs() {
  std::vector<float> x = {0.0f, -0.0f, 1e-7f, -1e-7f, 3.9f, -3.9f, 4.0f,  -4.0f,
                          4.1f, -4.1f, 6.0f,  -6.0f,  20.f, -20.f, 87.0f, -87.0f};
  std::mt19937 rng(20261218);
  std::normal_distribution<float> dist(0.0f, 3.0f);
  for (int i = 0; i < 4099; ++i) x.push_back(dist(rng));
  return x;
}

TEST(Activation, VectorisedFormsMatchTheScalarFormulas) {
  // GELU: Eigen's erf is a rational fit a few ulp from std::erf; exp the same for the logistic
  // ones. Bounds: absolute, and relative to |x| for SiLU and GELU (which grow like x).
  const struct {
    Act act;
    float tol;
  } cases[] = {
      {Act::kReLU, 0.0f}, {Act::kSiLU, 2e-6f}, {Act::kSigmoid, 2e-6f}, {Act::kGELU, 2e-6f}};
  const std::vector<float> x = inputs();
  for (const auto& c : cases) {
    std::vector<float> y = x;
    activate_inplace(c.act, y.data(), static_cast<int64_t>(y.size()));
    for (size_t i = 0; i < x.size(); ++i) {
      const float ref = activate(c.act, x[i]);
      ASSERT_NEAR(y[i], ref, c.tol * std::max(1.0f, std::abs(x[i])))
          << "act " << static_cast<int>(c.act) << " at x = " << x[i];
    }
  }
}

// A NaN in stays a NaN out, as with the scalar formulas: no activation turns a NaN from upstream
// (corrupt weights, an overflow) into a plausible number.
TEST(Activation, NaNStaysNaN) {
  for (Act act : {Act::kSiLU, Act::kSigmoid, Act::kGELU}) {
    std::vector<float> y = {1.0f, NAN, -2.0f};
    activate_inplace(act, y.data(), 3);
    EXPECT_TRUE(std::isnan(y[1])) << static_cast<int>(act);
    EXPECT_FALSE(std::isnan(y[0]) || std::isnan(y[2])) << static_cast<int>(act);
  }
}

}  // namespace
