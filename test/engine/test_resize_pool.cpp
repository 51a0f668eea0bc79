// Nearest resize (down/up by integer factors) and the zero-padded max-pool against their reference
// loops over swept shapes (odd sizes, borders, padding on every side, ceil_mode), 1 and 3 threads.
#include <gtest/gtest.h>

#include <random>
#include <sstream>

#include "jfd3/error.h"
#include "jfd3/kernels/pool.h"
#include "jfd3/kernels/resize.h"

namespace {

using namespace jfd3;

Tensor random_tensor(Shape s, std::mt19937& rng) {
  std::normal_distribution<float> dist(0.0f, 1.0f);
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

TEST(ResizeNearest, MatchesReferenceOverSweptShapes) {
  const int shapes[][3] = {{1, 1, 1}, {3, 8, 10}, {2, 7, 9}, {5, 13, 4}, {4, 2, 17}};
  std::mt19937 rng(7767517);
  for (const auto& s : shapes) {
    for (int f : {2, 3}) {
      for (int threads : {1, 3}) {
        ThreadPool pool(threads);
        std::ostringstream d;
        d << "shape=" << s[0] << "x" << s[1] << "x" << s[2] << " factor=" << f
          << " threads=" << threads;
        const Tensor x = random_tensor(Shape{s[0], s[1], s[2]}, rng);
        Tensor up(Shape{s[0], s[1] * f, s[2] * f}), up_ref(up.shape());
        resize_nearest_up(x, f, up, pool);
        resize_nearest_ref(x, static_cast<float>(f), up_ref);
        for (int64_t i = 0; i < up.numel(); ++i)
          ASSERT_EQ(up[i], up_ref[i]) << d.str() << " up at " << i;
        if (s[1] < f || s[2] < f) continue;
        Tensor down(Shape{s[0], s[1] / f, s[2] / f}), down_ref(down.shape());
        resize_nearest_down(x, f, down, pool);
        resize_nearest_ref(x, 1.0f / f, down_ref);
        for (int64_t i = 0; i < down.numel(); ++i) {
          ASSERT_EQ(down[i], down_ref[i]) << d.str() << " down at " << i;
        }
      }
    }
  }
}

// add_nearest_up = act(y + resize_nearest_up(x)), the upsampled map never written; exact, since
// each output is one addition either way.
TEST(AddNearestUp, EqualsResizeThenAdd) {
  const int shapes[][3] = {{1, 1, 1}, {2, 4, 5}, {4, 7, 9}, {3, 2, 17}};
  std::mt19937 rng(20261216);
  for (const auto& s : shapes) {
    for (int f : {2, 4}) {
      for (Act act : {Act::kNone, Act::kReLU}) {
        for (int threads : {1, 3}) {
          ThreadPool pool(threads);
          std::ostringstream d;
          d << "shape=" << s[0] << "x" << s[1] << "x" << s[2] << " factor=" << f
            << " relu=" << (act == Act::kReLU) << " threads=" << threads;
          const Tensor x = random_tensor(Shape{s[0], s[1], s[2]}, rng);
          Tensor y = random_tensor(Shape{s[0], s[1] * f, s[2] * f}, rng);
          Tensor expected(y.shape());
          resize_nearest_ref(x, static_cast<float>(f), expected);
          for (int64_t i = 0; i < y.numel(); ++i) expected[i] = activate(act, y[i] + expected[i]);
          add_nearest_up(x, f, act, y, pool);
          for (int64_t i = 0; i < y.numel(); ++i)
            ASSERT_EQ(y[i], expected[i]) << d.str() << " at " << i;
        }
      }
    }
  }
  ThreadPool pool(1);
  Tensor x(Shape{2, 3, 3}), wrong(Shape{2, 6, 5});
  EXPECT_THROW(add_nearest_up(x, 2, Act::kNone, wrong, pool), jfd3::Error);
}

// Spec §2.0: ×0.5 takes the even pixels, ×2 replicates into 2×2 blocks.
TEST(ResizeNearest, HalfAndDoubleByHand) {
  const Tensor x(Shape{1, 2, 4}, {0, 1, 2, 3, 4, 5, 6, 7});
  ThreadPool pool(1);
  Tensor half(Shape{1, 1, 2});
  resize_nearest_down(x, 2, half, pool);
  EXPECT_EQ(half[0], 0.0f);
  EXPECT_EQ(half[1], 2.0f);
  Tensor dbl(Shape{1, 2, 4});
  resize_nearest_up(half, 2, dbl, pool);
  const float expected[] = {0, 0, 2, 2, 0, 0, 2, 2};
  for (int i = 0; i < 8; ++i) EXPECT_EQ(dbl[i], expected[i]) << i;
  EXPECT_THROW(resize_nearest_up(x, 2, half, pool), jfd3::Error);
}

struct PoolCase {
  int c, h, w, k, s, pt, pl, pb, pr;
  bool ceil;
};

TEST(MaxPool2d, MatchesReferenceOverSweptShapes) {
  const PoolCase cases[] = {
      {16, 8, 10, 2, 1, 0, 0, 1, 1, true},  // the stem's pool
      {3, 7, 9, 2, 1, 0, 0, 1, 1, true},    // stem pool, odd sizes
      {2, 1, 1, 2, 1, 0, 0, 1, 1, true},    // 1x1 map: max(x, 0)
      {4, 9, 11, 3, 2, 1, 1, 1, 1, false},  // classic 3x3 s2 pad 1
      {4, 9, 11, 3, 2, 0, 0, 0, 0, true},   // ceil_mode clips the last window
      {5, 10, 7, 2, 2, 0, 1, 2, 0, true},   // asymmetric padding
      {3, 6, 6, 4, 3, 2, 2, 2, 2, false},   // windows over several pad rows
      {1, 5, 8, 3, 3, 0, 0, 0, 0, true},    // ceil with a 1-wide last window
      {4, 6, 45, 2, 1, 0, 0, 1, 1, true},   // the stem's pool on rows wider than a vector
      {2, 5, 37, 3, 1, 1, 1, 1, 1, false},  // stride 1 with a padded left column
  };
  std::mt19937 rng(7767517);
  for (const PoolCase& c : cases) {
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      std::ostringstream d;
      d << "c=" << c.c << " hw=" << c.h << "x" << c.w << " k=" << c.k << " s=" << c.s
        << " pad=" << c.pt << "," << c.pl << "," << c.pb << "," << c.pr << " ceil=" << c.ceil
        << " threads=" << threads;
      MaxPool2dParams p;
      p.kernel = c.k;
      p.stride = c.s;
      p.pad_top = c.pt;
      p.pad_left = c.pl;
      p.pad_bottom = c.pb;
      p.pad_right = c.pr;
      p.ceil_mode = c.ceil;
      // Negative values make the padded zeros win, which is what must be tested.
      const Tensor x = random_tensor(Shape{c.c, c.h, c.w}, rng);
      const Shape out = maxpool2d_output_shape(x.shape(), p);
      Tensor y(out), ref(out);
      maxpool2d(x, p, y, pool);
      maxpool2d_ref(x, p, ref);
      for (int64_t i = 0; i < y.numel(); ++i) ASSERT_EQ(y[i], ref[i]) << d.str() << " at " << i;
    }
  }
}

// Spec §2.0: the stem's pool keeps the unpadded size and the padded zeros take part.
TEST(MaxPool2d, StemPoolByHand) {
  const Tensor x(Shape{1, 2, 2}, {-1, -2, -3, 5});
  MaxPool2dParams p;
  p.pad_bottom = p.pad_right = 1;
  p.ceil_mode = true;
  ASSERT_EQ(maxpool2d_output_shape(x.shape(), p), (Shape{1, 2, 2}));
  Tensor y(Shape{1, 2, 2});
  ThreadPool pool(1);
  maxpool2d(x, p, y, pool);
  EXPECT_EQ(y[0], 5.0f);  // full 2x2 window
  EXPECT_EQ(y[1], 5.0f);  // {-2, 0, 5, 0}
  EXPECT_EQ(y[2], 5.0f);  // {-3, 5, 0, 0}
  EXPECT_EQ(y[3], 5.0f);
  const Tensor neg(Shape{1, 2, 2}, {-1, -2, -3, -4});
  maxpool2d(neg, p, y, pool);
  EXPECT_EQ(y[0], -1.0f);  // the only window without padding
  EXPECT_EQ(y[1], 0.0f);
  EXPECT_EQ(y[2], 0.0f);
  EXPECT_EQ(y[3], 0.0f);
}

}  // namespace
