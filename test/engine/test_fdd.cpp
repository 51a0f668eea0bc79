// Fdd (MIMO-UNet, spec §2.1) against the PyTorch reference: fed the golden "input", every traced
// inner feature (F0, F1, F2, F3, F5) within 1e-4 of its scale at both golden sizes; forward()
// allocates nothing once prepared; single-frame timing at 512x640 with 1 and 2 threads.
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <new>

#include "jfd3/error.h"
#include "jfd3/modules/fdd.h"
#include "parity.h"

// Counts heap allocations so the test can prove the frame loop makes none.
static std::atomic<long> g_allocations{0};
void* operator new(std::size_t n) {
  g_allocations.fetch_add(1, std::memory_order_relaxed);
  if (void* p = std::malloc(n == 0 ? 1 : n)) return p;
  throw std::bad_alloc();
}
// GCC cannot see that the replaced new and delete pair up (malloc/free) and warns.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmismatched-new-delete"
#endif
void operator delete(void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif

namespace {

using namespace jfd3;
using jfd3::testing::golden;
using jfd3::testing::near_golden;
using jfd3::testing::reference_weights;

using jfd3::testing::relative_error;

class FddParity : public ::testing::TestWithParam<const char*> {};

TEST_P(FddParity, MatchesGoldenFeatures) {
  const std::string size = GetParam();
  Fdd fdd;
  fdd.load(Weights(reference_weights(), "deblur."));
  const Tensor input = golden(size, "input");  // [3,H,W]
  fdd.prepare(input.dim(1), input.dim(2));
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Trace trace;
    Tensor f5, f3;
    fdd.forward(input, f5, f3, pool, &trace);
    for (const char* name : {"fdd.F0", "fdd.F1", "fdd.F2", "fdd.F3", "fdd.F5"}) {
      ASSERT_EQ(trace.count(name), 1u) << name << " not traced";
      const Tensor expected = golden(size, name);
      EXPECT_TRUE(near_golden(expected, trace[name])) << size << " " << name;
      std::printf("[parity] %s %-8s threads=%d max rel err %.3g\n", size.c_str(), name, threads,
                  relative_error(expected, trace[name]));
    }
    EXPECT_TRUE(near_golden(golden(size, "fdd.F5"), f5)) << "returned F5";
    EXPECT_TRUE(near_golden(golden(size, "fdd.F3"), f3)) << "returned F3";
  }
}

INSTANTIATE_TEST_SUITE_P(Sizes, FddParity, ::testing::Values("128x160", "512x640"));

TEST(Fdd, ForwardAllocatesNothingOncePrepared) {
  Fdd fdd;
  fdd.load(Weights(reference_weights(), "deblur."));
  const Tensor input = golden("128x160", "input");
  fdd.prepare(input.dim(1), input.dim(2));
  ThreadPool pool(2);
  Tensor f5, f3;
  fdd.forward(input, f5, f3, pool);  // sizes the caller's outputs
  const long before = g_allocations.load();
  fdd.forward(input, f5, f3, pool);
  EXPECT_EQ(g_allocations.load() - before, 0);
}

TEST(Fdd, RejectsBadSizes) {
  Fdd fdd;
  EXPECT_THROW(fdd.prepare(128, 160), jfd3::Error);  // not loaded
  fdd.load(Weights(reference_weights(), "deblur."));
  EXPECT_THROW(fdd.prepare(130, 160), jfd3::Error);
  fdd.prepare(128, 160);
  ThreadPool pool(1);
  Tensor f5, f3;
  EXPECT_THROW(fdd.forward(Tensor(Shape{3, 64, 160}), f5, f3, pool), jfd3::Error);
}

TEST(Fdd, Timing512x640) {
  Fdd fdd;
  fdd.load(Weights(reference_weights(), "deblur."));
  const Tensor input = golden("512x640", "input");
  fdd.prepare(input.dim(1), input.dim(2));
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Tensor f5, f3;
    double best = 1e30;
    for (int run = 0; run < 5; ++run) {
      const auto t0 = std::chrono::steady_clock::now();
      fdd.forward(input, f5, f3, pool);
      const auto t1 = std::chrono::steady_clock::now();
      best = std::min(best, std::chrono::duration<double, std::milli>(t1 - t0).count());
    }
    std::printf("[timing] Fdd 512x640 threads=%d min %.2f ms\n", threads, best);
  }
}

}  // namespace
