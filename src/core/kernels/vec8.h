// Eight floats as one GCC/Clang vector-extension value: one AVX register on x86-64-v3, two NEON
// registers on aarch64; the compiler picks the instructions, no intrinsics per architecture.
// Internal to jfd3_core (the direct conv, im2col and the transposed conv kernels).
#pragma once

#include <cstring>

namespace jfd3 {
namespace detail {

typedef float V8 __attribute__((vector_size(32)));

// Unaligned load / store of 8 consecutive floats.
inline V8 load8(const float* p) {
  V8 v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void store8(float* p, V8 v) { std::memcpy(p, &v, sizeof v); }

// The 8 even-indexed floats of p[0..16): the inputs of 8 adjacent output pixels at stride 2.
// (__builtin_shufflevector: Clang's, and GCC's since 12.)
inline V8 load8_even(const float* p) {
  return __builtin_shufflevector(load8(p), load8(p + 8), 0, 2, 4, 6, 8, 10, 12, 14);
}

}  // namespace detail
}  // namespace jfd3
