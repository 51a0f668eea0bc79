// The element-wise kernels and the map <-> token transpose against plain loops, at 1 and 3
// threads, on sizes that are not multiples of the transpose's 16 × 16 tiles or of any chunk.
#include <gtest/gtest.h>

#include <random>

#include "jfd3/kernels/elementwise.h"

namespace {

using namespace jfd3;

Tensor random_tensor(Shape s, std::mt19937& rng) {
  std::normal_distribution<float> dist(0.0f, 1.0f);
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

TEST(Elementwise, AddAndMultiply) {
  std::mt19937 rng(11);
  for (int threads : {1, 3}) {
    ThreadPool pool(threads);
    const Tensor a = random_tensor(Shape{3, 129, 131}, rng), b = random_tensor(a.shape(), rng);
    Tensor sum = a, prod(a.shape());
    add_inplace(sum.view(), b, pool);
    multiply(a, b, prod.view(), pool);
    for (int64_t i = 0; i < a.numel(); ++i) {
      ASSERT_EQ(sum[i], a[i] + b[i]) << i;
      ASSERT_EQ(prod[i], a[i] * b[i]) << i;
    }
  }
}

TEST(Elementwise, TransposeMapsToTokensAndBack) {
  std::mt19937 rng(12);
  const int64_t sizes[][2] = {{128, 1280}, {128, 320}, {1, 7}, {17, 33}, {16, 16}, {40, 3}};
  for (int threads : {1, 3}) {
    ThreadPool pool(threads);
    for (const auto& s : sizes) {
      const int64_t rows = s[0], cols = s[1];
      const Tensor src = random_tensor(Shape{rows, cols}, rng);
      Tensor t(Shape{cols, rows}), back(Shape{rows, cols});
      transpose(src.data(), rows, cols, t.data(), pool);
      for (int64_t r = 0; r < rows; ++r) {
        for (int64_t c = 0; c < cols; ++c) {
          ASSERT_EQ(t[c * rows + r], src[r * cols + c])
              << rows << "x" << cols << " at " << r << "," << c;
        }
      }
      transpose(t.data(), cols, rows, back.data(), pool);
      for (int64_t i = 0; i < src.numel(); ++i) ASSERT_EQ(back[i], src[i]) << rows << "x" << cols;
    }
  }
}

}  // namespace
