// AdaptiveAvgPool2d (spec §2.0): the listed bins for 160 and 128 inputs, and the prepared pool
// against the reference loop over swept shapes.
#include <gtest/gtest.h>

#include <random>
#include <vector>

#include "jfd3/kernels/adaptive_pool.h"

namespace {

using namespace jfd3;

std::vector<std::pair<int64_t, int64_t>> pairs(const std::vector<PoolBin>& bins) {
  std::vector<std::pair<int64_t, int64_t>> out;
  for (const PoolBin& b : bins) out.emplace_back(b.begin, b.end);
  return out;
}

TEST(AdaptivePool, SpecBins) {
  const std::vector<std::pair<int64_t, int64_t>> b160 = {{0, 23},   {22, 46},   {45, 69},  {68, 92},
                                                         {91, 115}, {114, 138}, {137, 160}};
  const std::vector<std::pair<int64_t, int64_t>> b128 = {{0, 19},  {18, 37},  {36, 55},  {54, 74},
                                                         {73, 92}, {91, 110}, {109, 128}};
  EXPECT_EQ(pairs(adaptive_pool_bins(160, 7)), b160);
  EXPECT_EQ(pairs(adaptive_pool_bins(128, 7)), b128);
  // Divisible sizes give disjoint equal bins.
  const std::vector<std::pair<int64_t, int64_t>> b14 = {{0, 2},  {2, 4},   {4, 6},  {6, 8},
                                                        {8, 10}, {10, 12}, {12, 14}};
  EXPECT_EQ(pairs(adaptive_pool_bins(14, 7)), b14);
}

TEST(AdaptivePool, MatchesReferenceOverSweptShapes) {
  std::mt19937 rng(7767517);
  std::normal_distribution<float> dist(0.0f, 1.0f);
  const int64_t shapes[][3] = {{1, 7, 7},    {3, 8, 9},     {5, 13, 23},
                               {16, 32, 40}, {2, 160, 128}, {4, 22, 7}};
  for (const auto& s : shapes) {
    Tensor x(Shape{s[0], s[1], s[2]});
    for (int64_t i = 0; i < x.numel(); ++i) x[i] = dist(rng);
    Tensor ref(Shape{s[0], 7, 7});
    adaptive_avg_pool2d_ref(x, 7, ref.view());
    AdaptiveAvgPool2d pool7(7);
    pool7.prepare(x.shape());
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      Tensor y(Shape{s[0], 7, 7});
      pool7.forward(x, y.view(), pool);
      for (int64_t i = 0; i < y.numel(); ++i) {
        ASSERT_NEAR(y[i], ref[i], 1e-6f)
            << "shape " << x.shape().str() << " threads " << threads << " at " << i;
      }
    }
  }
  // A hand-checked mean: 8 rows -> bin 0 is rows [0, 2), bin 1 rows [1, 3).
  Tensor x(Shape{1, 8, 7});
  for (int64_t i = 0; i < x.numel(); ++i) x[i] = static_cast<float>(i / 7);  // value = row
  Tensor y(Shape{1, 7, 7});
  adaptive_avg_pool2d_ref(x, 7, y.view());
  EXPECT_FLOAT_EQ(y[0], 0.5f);
  EXPECT_FLOAT_EQ(y[7], 1.5f);
  EXPECT_FLOAT_EQ(y[6 * 7], 6.5f);
}

}  // namespace
