// Element-wise activations (jfd3_spec.md §0) and the fused conv epilogue.
#pragma once

#include <cmath>
#include <cstdint>

namespace jfd3 {

enum class Act { kNone, kReLU, kSiLU, kGELU, kSigmoid };

inline float sigmoid(float x) { return 1.0f / (1.0f + std::exp(-x)); }

inline float activate(Act act, float x) {
  switch (act) {
    case Act::kNone:
      return x;
    case Act::kReLU:
      return x > 0.0f ? x : 0.0f;
    case Act::kSiLU:
      return x * sigmoid(x);
    case Act::kGELU:
      return 0.5f * x * (1.0f + std::erf(x * 0.70710678118654752f));  // exact erf form
    case Act::kSigmoid:
      return sigmoid(x);
  }
  return x;
}

// What a convolution does to its output in the same pass: y = post_scale·act(conv + bias) +
// post_bias. post_scale/post_bias carry HGNetv2's scalar LAB (spec §2.2), which cannot be folded
// into the next conv because of zero padding.
struct Epilogue {
  Act act = Act::kNone;
  float post_scale = 1.0f;
  float post_bias = 0.0f;

  float operator()(float v) const { return post_scale * activate(act, v) + post_bias; }
};

// Applies `act` in place to n values.
void activate_inplace(Act act, float* x, int64_t n);

}  // namespace jfd3
