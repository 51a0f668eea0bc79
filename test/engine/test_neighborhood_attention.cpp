// Neighbourhood attention (spec §2.0): window starts shifted inwards at the borders, the RPB
// gather, one-hot probes of both against the formula written out by hand, and the fast row
// kernel against the reference loop on non-square maps smaller than 20×20 (all borders).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>
#include <sstream>
#include <vector>

#include "jfd3/kernels/neighborhood_attention.h"

namespace {

using namespace jfd3;

Tensor random_tensor(Shape s, std::mt19937& rng, float sigma = 1.0f) {
  std::normal_distribution<float> dist(0.0f, sigma);
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

TEST(NeighborhoodAttention, WindowStarts) {
  NaWindows win;
  win.prepare(5, 9, 7);
  EXPECT_EQ(win.row_start, (std::vector<int32_t>{0, 0, 0, 1, 2, 3, 4, 4, 4}));
  EXPECT_EQ(win.col_start, (std::vector<int32_t>{0, 0, 0, 1, 2, 2, 2}));
  EXPECT_EQ(win.interior_begin, 2);
  EXPECT_EQ(win.interior_end, 5);
  win.prepare(7, 7, 8);  // H == K: every query sees the whole column range
  EXPECT_EQ(win.row_start, (std::vector<int32_t>(7, 0)));
  EXPECT_EQ(win.col_start, (std::vector<int32_t>{0, 0, 0, 0, 1, 1, 1, 1}));
  EXPECT_THROW(win.prepare(7, 6, 10), std::exception);
  EXPECT_THROW(win.prepare(4, 10, 10), std::exception);
}

// With one dominant logit at tap (a, b) the output is the value at (si + a, sj + b).
TEST(NeighborhoodAttention, OneHotLogitPicksWindowTap) {
  const int k = 5;
  const int64_t h = 9, w = 11, kk = k * k;
  Tensor value(Shape{1, h, w});
  for (int64_t i = 0; i < value.numel(); ++i) value[i] = static_cast<float>(i);  // = r·W + c
  Tensor rpb(Shape{1, 2 * k - 1, 2 * k - 1});
  rpb.fill(0.0f);
  for (int64_t a = 0; a < k; ++a) {
    for (int64_t b = 0; b < k; ++b) {
      Tensor logits(Shape{1, h, w, kk});
      logits.fill(0.0f);
      for (int64_t q = 0; q < h * w; ++q) logits[q * kk + a * k + b] = 60.0f;
      Tensor out(Shape{1, h, w});
      na2d_ref(logits, rpb, value, k, out.view());
      for (int64_t i = 0; i < h; ++i) {
        for (int64_t j = 0; j < w; ++j) {
          const int64_t si = std::min<int64_t>(std::max<int64_t>(i - 2, 0), h - k);
          const int64_t sj = std::min<int64_t>(std::max<int64_t>(j - 2, 0), w - k);
          ASSERT_NEAR(out[i * w + j], static_cast<float>((si + a) * w + sj + b), 1e-3f)
              << "query " << i << "," << j << " tap " << a << "," << b;
        }
      }
    }
  }
}

// With zero logits and one dominant RPB entry (dr, dc), a query attends to the key at relative
// offset (dr − (K−1), dc − (K−1)) when that key lies in its window.
TEST(NeighborhoodAttention, OneHotRpbPicksRelativeOffset) {
  const int k = 3;
  const int64_t h = 6, w = 5, kk = k * k, span = 2 * k - 1;
  Tensor value(Shape{1, h, w});
  for (int64_t i = 0; i < value.numel(); ++i) value[i] = static_cast<float>(i);
  Tensor logits(Shape{1, h, w, kk});
  logits.fill(0.0f);
  for (int64_t dr = 0; dr < span; ++dr) {
    for (int64_t dc = 0; dc < span; ++dc) {
      Tensor rpb(Shape{1, span, span});
      rpb.fill(0.0f);
      rpb[dr * span + dc] = 60.0f;
      Tensor out(Shape{1, h, w});
      na2d_ref(logits, rpb, value, k, out.view());
      for (int64_t i = 0; i < h; ++i) {
        for (int64_t j = 0; j < w; ++j) {
          const int64_t si = std::min<int64_t>(std::max<int64_t>(i - 1, 0), h - k);
          const int64_t sj = std::min<int64_t>(std::max<int64_t>(j - 1, 0), w - k);
          const int64_t r = i + dr - (k - 1), c = j + dc - (k - 1);
          if (r < si || r >= si + k || c < sj || c >= sj + k) continue;  // bias not in window
          ASSERT_NEAR(out[i * w + j], static_cast<float>(r * w + c), 1e-3f)
              << "query " << i << "," << j << " rpb " << dr << "," << dc;
        }
      }
    }
  }
}

TEST(NeighborhoodAttention, ExpInplace) {
  std::vector<float> x;
  for (float v = -100.0f; v <= 100.0f; v += 0.0137f) x.push_back(v);
  x.push_back(0.0f);
  std::vector<float> y = x;
  exp_inplace(y.data(), static_cast<int64_t>(y.size()));
  for (size_t i = 0; i < x.size(); ++i) {
    const double want = std::exp(std::min(std::max(double(x[i]), -87.0), 88.0));  // clamped
    ASSERT_NEAR(y[i] / want, 1.0, 2e-7) << "x = " << x[i];
  }
  EXPECT_EQ(y.back(), 1.0f);
}

struct Case {
  int k;
  int64_t g, d, h, w;
};

TEST(NeighborhoodAttention, FastMatchesReference) {
  // Maps under 20×20 (every window touches a border), then wider rows whose interior takes the
  // register-block path (16 columns; exactly one block, and blocks with an overlapping tail).
  const Case cases[] = {{5, 4, 2, 9, 13}, {7, 4, 2, 13, 19}, {7, 4, 2, 7, 7},   {5, 2, 3, 5, 11},
                        {3, 3, 1, 8, 4},  {7, 1, 2, 19, 8},  {5, 4, 2, 16, 12}, {1, 2, 2, 3, 4},
                        {3, 1, 1, 3, 18}, {5, 2, 2, 6, 23},  {7, 4, 2, 9, 40},  {7, 2, 1, 8, 57}};
  std::mt19937 rng(7767517);
  for (const Case& c : cases) {
    const int64_t kk = c.k * c.k, span = 2 * c.k - 1;
    const Tensor logits = random_tensor(Shape{c.g, c.h, c.w, kk}, rng, 2.0f);  // NATTEN layout
    const Tensor rpb = random_tensor(Shape{c.g, span, span}, rng);
    const Tensor value = random_tensor(Shape{c.g * c.d, c.h, c.w}, rng);
    Tensor ref(value.shape());
    na2d_ref(logits, rpb, value, c.k, ref.view());
    NaWindows win;
    win.prepare(c.k, c.h, c.w);
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      Tensor tap_major(Shape{c.g, kk, c.h, c.w});  // [G, K·K, H, W]
      for (int64_t g = 0; g < c.g; ++g) {
        for (int64_t n = 0; n < c.h * c.w; ++n) {
          for (int64_t t = 0; t < kk; ++t) {
            tap_major[(g * kk + t) * c.h * c.w + n] = logits[(g * c.h * c.w + n) * kk + t];
          }
        }
      }
      Tensor out(value.shape());
      out.fill(NAN);
      na2d(win, tap_major.view(), rpb, value, out.view(), pool);
      for (int64_t i = 0; i < out.numel(); ++i) {
        ASSERT_NEAR(out[i], ref[i], 1e-5f)
            << "K=" << c.k << " G=" << c.g << " D=" << c.d << " hw=" << c.h << "x" << c.w
            << " threads=" << threads << " at channel " << i / (c.h * c.w) << " pixel "
            << (i % (c.h * c.w)) / c.w << "," << i % c.w;
      }
      // The probabilities left in the logits buffer sum to one per query.
      for (int64_t g = 0; g < c.g; ++g) {
        for (int64_t n = 0; n < c.h * c.w; ++n) {
          double s = 0.0;
          for (int64_t t = 0; t < kk; ++t) s += tap_major[(g * kk + t) * c.h * c.w + n];
          ASSERT_NEAR(s, 1.0, 1e-5) << "K=" << c.k << " query " << n;
        }
      }
    }
  }
}

}  // namespace
