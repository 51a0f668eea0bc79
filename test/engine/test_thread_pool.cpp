// ThreadPool: chunk c runs on thread c (what makes scratch(c) private to a chunk), chunks cover
// [0, n) exactly once, and per-thread scratch keeps its memory across calls.
#include <gtest/gtest.h>

#include <atomic>
#include <cstdint>
#include <mutex>
#include <set>
#include <thread>
#include <vector>

#include "jfd3/thread_pool.h"

namespace {

using jfd3::ThreadPool;

TEST(ThreadPool, ChunksCoverTheRangeOnceEachOnItsOwnThread) {
  for (int threads : {1, 2, 3}) {
    ThreadPool pool(threads);
    for (int round = 0; round < 50; ++round) {
      std::vector<std::atomic<int>> hits(1000);
      std::vector<std::thread::id> owner(static_cast<std::size_t>(threads));
      std::mutex m;
      std::set<int> seen_chunks;
      pool.parallel_for_chunks(
          1000,
          [&](int chunk, int64_t b, int64_t e) {
            {
              std::lock_guard<std::mutex> lock(m);
              EXPECT_TRUE(seen_chunks.insert(chunk).second) << "chunk " << chunk << " twice";
              owner[static_cast<std::size_t>(chunk)] = std::this_thread::get_id();
            }
            for (int64_t i = b; i < e; ++i) hits[static_cast<std::size_t>(i)]++;
          },
          1);
      for (const auto& h : hits) ASSERT_EQ(h.load(), 1);
      ASSERT_EQ(static_cast<int>(seen_chunks.size()), threads);
      EXPECT_EQ(owner[0], std::this_thread::get_id()) << "chunk 0 runs on the caller";
      std::set<std::thread::id> distinct(owner.begin(), owner.end());
      EXPECT_EQ(static_cast<int>(distinct.size()), threads);
    }
  }
}

TEST(ThreadPool, ScratchIsPerThreadAndGrowsOnlyOnLargerRequests) {
  ThreadPool pool(2);
  EXPECT_EQ(pool.scratch_bytes(), 0);
  float* a0 = pool.scratch(0, 100);
  float* a1 = pool.scratch(1, 100);
  EXPECT_NE(a0, a1);
  EXPECT_EQ(reinterpret_cast<std::uintptr_t>(a0) % 64, 0u);
  a0[99] = 42.0f;
  EXPECT_EQ(pool.scratch(0, 50), a0) << "a smaller request reuses the buffer";
  EXPECT_EQ(a0[99], 42.0f);
  EXPECT_GE(pool.scratch_bytes(), 2 * 100 * 4);
  float* b0 = pool.scratch(0, 1 << 20);
  b0[(1 << 20) - 1] = 1.0f;  // the whole request is usable (ASan/valgrind would see an overrun)
  EXPECT_GE(pool.scratch_bytes(), (1 << 20) * 4);
}

}  // namespace
