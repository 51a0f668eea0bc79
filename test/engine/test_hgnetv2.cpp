// HgnetStem (spec §2.2) and HgnetStages (§2.4) against the PyTorch reference. The stem is fed the
// golden "fdd.F5" and must give "backbone.stem"; the stages are fed the golden
// "backbone.guide_out" and must give "backbone.stage0", "backbone.stage1", "backbone.C4",
// "backbone.C5", each within 1e-4 of its scale at both golden sizes. Also: forward() allocates
// nothing once prepared; single-frame timing at 512x640 with 1 and 2 threads.
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <new>

#include "jfd3/error.h"
#include "jfd3/modules/hgnetv2.h"
#include "parity.h"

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

void report(const std::string& size, const std::string& name, int threads, const Tensor& expected,
            ConstTensorView actual) {
  EXPECT_TRUE(near_golden(expected, actual)) << size << " " << name << " threads=" << threads;
  std::printf("[parity] %s %-16s threads=%d max rel err %.3g\n", size.c_str(), name.c_str(),
              threads, relative_error(expected, actual));
}

class HgnetParity : public ::testing::TestWithParam<const char*> {};

TEST_P(HgnetParity, StemMatchesGolden) {
  const std::string size = GetParam();
  HgnetStem stem;
  stem.load(Weights(reference_weights(), "backbone.stem."));
  const Tensor d = golden(size, "fdd.F5");  // [3,H,W]
  stem.prepare(d.dim(1), d.dim(2));
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Trace trace;
    Tensor out;
    stem.forward(d, out, pool, &trace);
    const Tensor expected = golden(size, "backbone.stem");
    report(size, "backbone.stem", threads, expected, out);
    ASSERT_EQ(trace.count("backbone.stem"), 1u);
    EXPECT_TRUE(near_golden(expected, trace["backbone.stem"]));
  }
}

TEST_P(HgnetParity, StagesMatchGolden) {
  const std::string size = GetParam();
  HgnetStages stages;
  stages.load(Weights(reference_weights(), "backbone."));
  const Tensor x = golden(size, "backbone.guide_out");  // [16,H/4,W/4]
  stages.prepare(x.dim(1), x.dim(2));
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Trace trace;
    Tensor c4, c5;
    stages.forward(x, c4, c5, pool, &trace);
    for (const char* name : {"backbone.stage0", "backbone.stage1", "backbone.C4", "backbone.C5"}) {
      ASSERT_EQ(trace.count(name), 1u) << name << " not traced";
      report(size, name, threads, golden(size, name), trace[name]);
    }
    EXPECT_TRUE(near_golden(golden(size, "backbone.C4"), c4)) << "returned C4";
    EXPECT_TRUE(near_golden(golden(size, "backbone.C5"), c5)) << "returned C5";
  }
}

INSTANTIATE_TEST_SUITE_P(Sizes, HgnetParity, ::testing::Values("128x160", "512x640"));

TEST(Hgnetv2, ForwardAllocatesNothingOncePrepared) {
  HgnetStem stem;
  stem.load(Weights(reference_weights(), "backbone.stem."));
  HgnetStages stages;
  stages.load(Weights(reference_weights(), "backbone."));
  const Tensor d = golden("128x160", "fdd.F5");
  const Tensor x = golden("128x160", "backbone.guide_out");
  stem.prepare(d.dim(1), d.dim(2));
  stages.prepare(x.dim(1), x.dim(2));
  ThreadPool pool(2);
  Tensor s, c4, c5;
  stem.forward(d, s, pool);  // sizes the caller's outputs
  stages.forward(x, c4, c5, pool);
  const long before = g_allocations.load();
  stem.forward(d, s, pool);
  stages.forward(x, c4, c5, pool);
  EXPECT_EQ(g_allocations.load() - before, 0);
}

TEST(Hgnetv2, RejectsBadSizes) {
  HgnetStem stem;
  stem.load(Weights(reference_weights(), "backbone.stem."));
  EXPECT_THROW(stem.prepare(120, 160), jfd3::Error);
  HgnetStages stages;
  stages.load(Weights(reference_weights(), "backbone."));
  EXPECT_THROW(stages.prepare(30, 40), jfd3::Error);
  stages.prepare(32, 40);
  ThreadPool pool(1);
  Tensor c4, c5;
  EXPECT_THROW(stages.forward(Tensor(Shape{8, 32, 40}), c4, c5, pool), jfd3::Error);
}

TEST(Hgnetv2, Timing512x640) {
  HgnetStem stem;
  stem.load(Weights(reference_weights(), "backbone.stem."));
  HgnetStages stages;
  stages.load(Weights(reference_weights(), "backbone."));
  const Tensor d = golden("512x640", "fdd.F5");
  const Tensor x = golden("512x640", "backbone.guide_out");
  stem.prepare(d.dim(1), d.dim(2));
  stages.prepare(x.dim(1), x.dim(2));
  for (int threads : {1, 2}) {
    ThreadPool pool(threads);
    Tensor s, c4, c5;
    double best_stem = 1e30, best_stages = 1e30;
    for (int run = 0; run < 5; ++run) {
      const auto t0 = std::chrono::steady_clock::now();
      stem.forward(d, s, pool);
      const auto t1 = std::chrono::steady_clock::now();
      stages.forward(x, c4, c5, pool);
      const auto t2 = std::chrono::steady_clock::now();
      best_stem = std::min(best_stem, std::chrono::duration<double, std::milli>(t1 - t0).count());
      best_stages =
          std::min(best_stages, std::chrono::duration<double, std::milli>(t2 - t1).count());
    }
    std::printf("[timing] HgnetStem 512x640 threads=%d min %.2f ms\n", threads, best_stem);
    std::printf("[timing] HgnetStages 512x640 threads=%d min %.2f ms\n", threads, best_stages);
  }
}

}  // namespace
