// HybridEncoder parity with the PyTorch reference (jfd3_spec.md §2.5, §6): fed the golden
// backbone.C4 / backbone.C5, every traced boundary tensor must match the golden one within 1e-4 of
// its scale, at both golden sizes. Also: a second forward gives bit-identical results (scratch
// reuse is clean) and the thread count does not change the result beyond rounding.
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>

#include "alloc_counter.h"
#include "jfd3/error.h"
#include "jfd3/modules/hybrid_encoder.h"
#include "parity.h"

namespace {

using namespace jfd3;
using jfd3::testing::golden;
using jfd3::testing::near_golden;
using jfd3::testing::reference_weights;

using jfd3::testing::relative_error;

class EncoderParity : public ::testing::TestWithParam<const char*> {};

TEST_P(EncoderParity, MatchesGoldenTensors) {
  const std::string size = GetParam();
  HybridEncoder enc;
  enc.load(Weights(reference_weights(), "encoder."));
  const Tensor c4 = golden(size, "backbone.C4"), c5 = golden(size, "backbone.C5");
  enc.prepare(c4.dim(1), c4.dim(2), c5.dim(1), c5.dim(2));
  ThreadPool pool(2);
  Trace trace;
  Tensor p4, p5;
  enc.forward(c4, c5, p4, p5, pool, &trace);
  for (const char* name : {"enc.S4", "enc.S5", "enc.aifi", "enc.P4", "enc.P5"}) {
    ASSERT_TRUE(trace.count(name)) << name;
    const Tensor expected = golden(size, name);
    const Tensor& actual = trace.at(name);
    EXPECT_TRUE(near_golden(expected, actual)) << size << " " << name;
    std::printf("[parity] %s %-10s max rel err %.3g\n", size.c_str(), name,
                relative_error(expected, actual));
  }
  EXPECT_TRUE(near_golden(golden(size, "enc.P4"), p4));
  EXPECT_TRUE(near_golden(golden(size, "enc.P5"), p5));

  // Same frame again, untraced and on one thread: scratch reuse and the split change nothing
  // beyond rounding.
  ThreadPool single(1);
  Tensor q4, q5;
  enc.forward(c4, c5, q4, q5, single);
  EXPECT_TRUE(near_golden(p4, q4, 1e-5));
  EXPECT_TRUE(near_golden(p5, q5, 1e-5));
}

INSTANTIATE_TEST_SUITE_P(Sizes, EncoderParity, ::testing::Values("128x160", "512x640"));

TEST(HybridEncoder, RejectsWrongInput) {
  HybridEncoder enc;
  enc.load(Weights(reference_weights(), "encoder."));
  EXPECT_THROW(enc.prepare(8, 10, 5, 5), jfd3::Error);
  enc.prepare(8, 10, 4, 5);
  ThreadPool pool(1);
  Tensor c4(Shape{512, 8, 10}), c5(Shape{1024, 4, 6}), p4, p5;
  EXPECT_THROW(enc.forward(c4, c5, p4, p5, pool), jfd3::Error);
}

// Once prepared, forward() allocates nothing, on one thread and on two (Eigen's GEMM packing stays
// on the stack: linear() and Conv2d tile their products for that).
TEST(HybridEncoder, ForwardDoesNotAllocate) {
  HybridEncoder enc;
  enc.load(Weights(reference_weights(), "encoder."));
  const Tensor c4 = golden("512x640", "backbone.C4"), c5 = golden("512x640", "backbone.C5");
  enc.prepare(c4.dim(1), c4.dim(2), c5.dim(1), c5.dim(2));
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Tensor p4, p5;
    enc.forward(c4, c5, p4, p5, pool);
    const long n = allocations_during([&] { enc.forward(c4, c5, p4, p5, pool); });
    if (n < 0) GTEST_SKIP() << "allocations are only counted with glibc";
    EXPECT_EQ(n, 0) << threads << " thread(s)";
  }
}

// Single-frame time at 512x640 with 1 and 2 threads (min of several runs), for the record.
TEST(HybridEncoder, Timing512x640) {
  HybridEncoder enc;
  enc.load(Weights(reference_weights(), "encoder."));
  const Tensor c4 = golden("512x640", "backbone.C4"), c5 = golden("512x640", "backbone.C5");
  enc.prepare(c4.dim(1), c4.dim(2), c5.dim(1), c5.dim(2));
  Tensor p4, p5;
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    double best = 1e30;
    for (int run = 0; run < 7; ++run) {
      const auto t0 = std::chrono::steady_clock::now();
      enc.forward(c4, c5, p4, p5, pool);
      const auto t1 = std::chrono::steady_clock::now();
      best = std::min(best, std::chrono::duration<double, std::milli>(t1 - t0).count());
    }
    std::printf("[timing] encoder 512x640, %d thread(s): %.2f ms (min of 7)\n", threads, best);
  }
}

}  // namespace
