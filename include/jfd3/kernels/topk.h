// Top-k selection: the indices of the k largest of n values, in descending order of value, ties
// broken by the lower index (a strict total order, so the result is unique; NaN ranks below every
// number). Used by the decoder's query selection (jfd3_spec.md §2.6.1 step 5); the post-processor
// (§2.7) ranks its detections by the same order.
//
// topk() is allocation-free: the caller provides `scratch` with room for n indices. It runs a
// partial sort (std::nth_element, then std::sort of the k kept). topk_ref is the plain O(n·k)
// selection loop of the definition, kept compiled for tests.
#pragma once

#include <cmath>
#include <cstdint>

namespace jfd3 {

// True when (values[a], a) ranks before (values[b], b).
inline bool topk_before(const float* values, int64_t a, int64_t b) {
  const float va = values[a], vb = values[b];
  if (va > vb) return true;
  if (va < vb) return false;
  const bool na = std::isnan(va), nb = std::isnan(vb);
  if (na != nb) return nb;  // a number ranks before NaN
  return a < b;             // equal values (or both NaN): lower index first
}

// indices [k] and scratch [n]; 0 <= k <= n.
void topk(const float* values, int64_t n, int64_t k, int64_t* indices, int64_t* scratch);

// The reference: k passes, each picking the best value ranked after the previous pick.
void topk_ref(const float* values, int64_t n, int64_t k, int64_t* indices);

}  // namespace jfd3
