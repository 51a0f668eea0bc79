// topk() against the selection-loop reference and against a stable sort, over swept n and k with
// many ties (values drawn from a small set), NaN, and the edge cases k = 0, k = n, n = 1.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <random>
#include <vector>

#include "jfd3/error.h"
#include "jfd3/kernels/topk.h"

namespace {

using namespace jfd3;

// Descending by value, ties by index, NaN last: a stable sort on "greater" over indices.
std::vector<int64_t> sorted_order(const std::vector<float>& v) {
  std::vector<int64_t> idx(v.size());
  std::iota(idx.begin(), idx.end(), 0);
  std::stable_sort(idx.begin(), idx.end(), [&](int64_t a, int64_t b) {
    if (std::isnan(v[a]) || std::isnan(v[b])) return !std::isnan(v[a]) && std::isnan(v[b]);
    return v[a] > v[b];
  });
  return idx;
}

TEST(TopK, MatchesReferenceAndStableSort) {
  std::mt19937 rng(7767517);
  for (int64_t n : {1, 2, 7, 100, 301, 1600}) {
    for (int distinct : {2, 5, 1000000}) {
      for (bool with_nan : {false, true}) {
        std::uniform_int_distribution<int> pick(0, distinct - 1);
        std::vector<float> v(n);
        for (float& x : v) x = float(pick(rng)) * 0.25f - 3.0f;
        if (with_nan) v[n / 2] = NAN;
        const std::vector<int64_t> expected = sorted_order(v);
        for (int64_t k : {int64_t{0}, int64_t{1}, std::min<int64_t>(n, 5), n / 2, n}) {
          std::vector<int64_t> fast(k + 1, -7), ref(k + 1, -7), scratch(n);
          topk(v.data(), n, k, fast.data(), scratch.data());
          topk_ref(v.data(), n, k, ref.data());
          for (int64_t j = 0; j < k; ++j) {
            ASSERT_EQ(fast[j], expected[j]) << "n=" << n << " k=" << k << " distinct=" << distinct
                                            << " nan=" << with_nan << " at " << j;
            ASSERT_EQ(ref[j], expected[j]) << "reference, n=" << n << " k=" << k << " at " << j;
          }
          ASSERT_EQ(fast[k], -7) << "wrote past k";
        }
      }
    }
  }
}

TEST(TopK, TiesGoToTheLowerIndex) {
  const float v[6] = {1.0f, 3.0f, 3.0f, -1.0f, 3.0f, 2.0f};
  int64_t idx[4], scratch[6];
  topk(v, 6, 4, idx, scratch);
  EXPECT_EQ(idx[0], 1);
  EXPECT_EQ(idx[1], 2);
  EXPECT_EQ(idx[2], 4);
  EXPECT_EQ(idx[3], 5);
}

TEST(TopK, RejectsBadK) {
  const float v[3] = {0.0f, 1.0f, 2.0f};
  int64_t idx[4], scratch[3];
  EXPECT_THROW(topk(v, 3, 4, idx, scratch), jfd3::Error);
  EXPECT_THROW(topk_ref(v, 3, -1, idx), jfd3::Error);
}

}  // namespace
