// Neighbourhood attention (spec §2.0): window starts shifted inwards at the borders, the RPB
// gather, one-hot probes of both against the formula written out by hand, and the fast row
// kernel (FSGM's affine logits) against the reference loop, borders and interior blocks.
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

// The fused form with FSGM's affine logits (base + u0·c0 + u1·c1 per tap) against the
// reference fed the same logits: K = 5 and 7, rows with no interior block (every column through
// the per-column path), exactly one block, blocks with an overlapping tail, wide logits.
TEST(NeighborhoodAttention, AffineLogitsMatchReference) {
  const struct {
    int k;
    int64_t h, w;
    float scale;
  } cases[] = {{5, 9, 13, 1.0f},  {7, 13, 19, 1.0f}, {7, 8, 22, 2.0f},
               {5, 10, 40, 1.0f}, {7, 11, 57, 3.0f}, {5, 6, 160, 1.0f}};
  std::mt19937 rng(20261218);
  for (const auto& c : cases) {
    const int64_t kk = c.k * c.k, span = 2 * c.k - 1, hw = c.h * c.w;
    const Tensor u = random_tensor(Shape{2, c.h, c.w}, rng, c.scale);
    const Tensor coef = random_tensor(Shape{3, kk}, rng, c.scale);  // base, c0, c1
    const Tensor rpb = random_tensor(Shape{1, span, span}, rng);
    const Tensor value = random_tensor(Shape{2, c.h, c.w}, rng);
    Tensor logits(Shape{1, c.h, c.w, kk});  // NATTEN layout, for the reference
    for (int64_t n = 0; n < hw; ++n) {
      for (int64_t t = 0; t < kk; ++t) {
        logits[n * kk + t] = coef[t] + u[n] * coef[kk + t] + u[hw + n] * coef[2 * kk + t];
      }
    }
    Tensor ref(value.shape());
    na2d_ref(logits, rpb, value, c.k, ref.view());
    NaWindows win;
    win.prepare(c.k, c.h, c.w);
    Tensor out(value.shape());
    out.fill(NAN);
    for (int64_t i = 0; i < c.h; ++i) {
      na2d_row_affine(win, rpb.data(), i, u.data() + i * c.w, u.data() + hw + i * c.w, coef.data(),
                      coef.data() + kk, coef.data() + 2 * kk, value.data(), out.data());
    }
    for (int64_t i = 0; i < out.numel(); ++i) {
      ASSERT_NEAR(out[i], ref[i], 1e-5f)
          << "K=" << c.k << " hw=" << c.h << "x" << c.w << " at channel " << i / hw << " pixel "
          << (i % hw) / c.w << "," << i % c.w;
    }
  }
}

}  // namespace
