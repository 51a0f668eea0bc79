// FSGM (spec §2.3) against the PyTorch reference: fed the golden stem output and the golden
// structure prior F3, every traced tensor at both golden sizes within 1e-4 of its scale. Also:
// results independent of the thread count, no heap allocation in a prepared forward, and the
// single-frame time at 512×640 with 1 and 2 threads.
#include <gtest/gtest.h>

#include <malloc.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <string>

#include "alloc_counter.h"
#include "jfd3/error.h"
#include "jfd3/modules/fsgm.h"
#include "parity.h"

namespace {

using namespace jfd3;
using jfd3::testing::golden;
using jfd3::testing::near_golden;
using jfd3::testing::reference_weights;

const char* const kTraced[] = {"fsgm.hf",   "fsgm.key_map", "fsgm.q",        "fsgm.k",
                               "fsgm.attn", "fsgm.lepe",    "backbone.fsgm", "backbone.guide_out"};

using jfd3::testing::relative_error;

class FsgmParity : public ::testing::TestWithParam<std::string> {};

TEST_P(FsgmParity, MatchesGolden) {
  const std::string size = GetParam();
  const Weights weights(reference_weights(), "backbone.");
  Fsgm fsgm;
  fsgm.load(weights);
  const Tensor stem = golden(size, "backbone.stem");  // [16, h, w]
  const Tensor prior = golden(size, "fdd.F3");        // [3, h, w]
  fsgm.prepare(stem.dim(1), stem.dim(2));
  ThreadPool pool(2);
  Trace trace;
  Tensor out;
  fsgm.forward(stem, prior, out, pool, &trace);
  for (const char* name : kTraced) {
    ASSERT_TRUE(trace.count(name)) << "not traced: " << name;
    const Tensor expected = golden(size, name);
    EXPECT_TRUE(near_golden(expected, trace.at(name))) << size << " " << name;
    if (expected.shape() == trace.at(name).shape()) {
      std::printf("[ parity ] %s %-20s max rel error %.3g\n", size.c_str(), name,
                  relative_error(expected, trace.at(name)));
    }
  }
  EXPECT_TRUE(near_golden(golden(size, "backbone.guide_out"), out)) << size << " output";

  // Any thread count gives the same result.
  for (int threads : {1, 3}) {
    ThreadPool other(threads);
    Tensor again;
    fsgm.forward(stem, prior, again, other);
    EXPECT_TRUE(near_golden(out, again, 1e-6)) << size << " threads " << threads;
  }
}

INSTANTIATE_TEST_SUITE_P(Sizes, FsgmParity, ::testing::Values("128x160", "512x640"));

TEST(Fsgm, PreparedForwardDoesNotAllocate) {
#if !defined(JFD3_COUNT_ALLOCATIONS)
  GTEST_SKIP() << "allocations are counted with glibc's allocator only (not under ASan)";
#endif
  const Weights weights(reference_weights(), "backbone.");
  Fsgm fsgm;
  fsgm.load(weights);
  const Tensor stem = golden("512x640", "backbone.stem");
  const Tensor prior = golden("512x640", "fdd.F3");
  fsgm.prepare(stem.dim(1), stem.dim(2));
  ThreadPool pool(2);
  Tensor out;
  fsgm.forward(stem, prior, out, pool);  // first call sizes `out`
  EXPECT_EQ(allocations_during([&] {
              fsgm.forward(stem, prior, out, pool);
              fsgm.forward(stem, prior, out, pool);
            }),
            0);
}

TEST(Fsgm, RejectsBadSizes) {
  const Weights weights(reference_weights(), "backbone.");
  Fsgm fsgm;
  EXPECT_THROW(fsgm.prepare(32, 40), Error);  // not loaded
  fsgm.load(weights);
  EXPECT_THROW(fsgm.prepare(30, 40), Error);  // not divisible by 4
  EXPECT_THROW(fsgm.prepare(4, 40), Error);   // smaller than the 7×7 window
  fsgm.prepare(32, 40);
  ThreadPool pool(1);
  Tensor out;
  EXPECT_THROW(fsgm.forward(Tensor(Shape{16, 32, 44}), Tensor(Shape{3, 32, 44}), out, pool), Error);
}

TEST(Fsgm, TimingAt512x640) {
  const Weights weights(reference_weights(), "backbone.");
  Fsgm fsgm;
  fsgm.load(weights);
  const Tensor stem = golden("512x640", "backbone.stem");
  const Tensor prior = golden("512x640", "fdd.F3");
  fsgm.prepare(stem.dim(1), stem.dim(2));
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Tensor out;
    fsgm.forward(stem, prior, out, pool);
    double best = 1e30, total = 0.0;
    const int runs = 20;
    for (int r = 0; r < runs; ++r) {
      const auto t0 = std::chrono::steady_clock::now();
      fsgm.forward(stem, prior, out, pool);
      const double ms =
          std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
      best = std::min(best, ms);
      total += ms;
    }
    std::printf(
        "[ timing ] FSGM 512x640 (map %lldx%lld), %d thread(s): min %.3f ms, mean %.3f ms\n",
        static_cast<long long>(stem.dim(1)), static_cast<long long>(stem.dim(2)), threads, best,
        total / runs);
  }
}

}  // namespace
