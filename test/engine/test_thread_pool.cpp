// ThreadPool: the pieces cover [0, n) exactly once, cut at whole grains; each piece gets the index
// of the thread that runs it (0 = the caller; what makes scratch(t) private); a thread that does
// not come leaves its pieces to the others; per-thread scratch keeps its memory across calls and
// can be reserved for every thread up front.
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cstdint>
#include <map>
#include <mutex>
#include <set>
#include <thread>
#include <vector>

#include "jfd3/thread_pool.h"

namespace {

using jfd3::ThreadPool;

TEST(ThreadPool, PiecesCoverTheRangeOnceAtWholeGrainsEachToldItsThread) {
  for (int threads : {1, 2, 3}) {
    ThreadPool pool(threads);
    std::map<int, std::thread::id> owner;  // thread index -> the OS thread that ran it
    for (int64_t grain : {1, 6, 64}) {
      for (int64_t n : {1, 5, 300, 1000, 20480}) {
        std::vector<std::atomic<int>> hits(static_cast<std::size_t>(n));
        std::mutex m;
        int64_t pieces = 0, longest = 0;
        pool.parallel_for_chunks(
            n,
            [&](int thread, int64_t b, int64_t e) {
              {
                std::lock_guard<std::mutex> lock(m);
                ++pieces;
                longest = std::max(longest, e - b);
                EXPECT_TRUE(thread >= 0 && thread < threads);
                const auto it = owner.emplace(thread, std::this_thread::get_id()).first;
                EXPECT_EQ(it->second, std::this_thread::get_id()) << "thread index " << thread;
                EXPECT_EQ(b % grain, 0) << "a piece starts inside a grain";
                EXPECT_TRUE(e % grain == 0 || e == n) << "a piece ends inside a grain";
              }
              for (int64_t i = b; i < e; ++i) hits[static_cast<std::size_t>(i)]++;
            },
            grain);
        for (const auto& h : hits) ASSERT_EQ(h.load(), 1) << "n " << n << " grain " << grain;
        EXPECT_EQ(pieces, pool.pieces(n, grain)) << "n " << n << " grain " << grain;
        EXPECT_EQ(longest, pool.max_piece(n, grain)) << "n " << n << " grain " << grain;
        EXPECT_LE(pieces, int64_t{threads} * ThreadPool::kPiecesPerThread);
      }
    }
    if (owner.count(0)) {
      EXPECT_EQ(owner[0], std::this_thread::get_id()) << "0 is the caller";
    }
    std::set<std::thread::id> distinct;
    for (const auto& [index, id] : owner) distinct.insert(id);
    EXPECT_EQ(distinct.size(), owner.size()) << "two indices on one thread";
  }
}

TEST(ThreadPool, AThreadThatStallsLeavesItsShareToTheOthers) {
  // Thread 1 stalls 50 ms in the first piece it takes (as if the OS had set it aside) while the
  // caller's pieces take 1 ms each: the caller runs every other piece meanwhile, where a fixed
  // half per thread would have left half of them waiting for thread 1.
  ThreadPool pool(2);
  const int pieces = 2 * ThreadPool::kPiecesPerThread;
  int rounds_with_worker = 0;
  for (int round = 0; round < 5; ++round) {
    std::atomic<int> by_worker{0}, by_caller{0};
    pool.parallel_for_chunks(
        int64_t{pieces} * 64,
        [&](int thread, int64_t, int64_t) {
          if (thread == 1) {
            by_worker++;
            std::this_thread::sleep_for(std::chrono::milliseconds(50));
          } else {
            by_caller++;
            std::this_thread::sleep_for(std::chrono::milliseconds(1));
          }
        },
        64);
    EXPECT_LE(by_worker.load(), 1) << "round " << round;
    EXPECT_EQ(by_worker.load() + by_caller.load(), pieces);
    rounds_with_worker += by_worker.load();
  }
  EXPECT_GE(rounds_with_worker, 1) << "the worker never came in 5 rounds of 7+ ms";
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

TEST(ThreadPool, ReservedScratchServesEveryThreadWithoutGrowing) {
  ThreadPool pool(3);
  pool.reserve_scratch(5000);
  const int64_t bytes = pool.scratch_bytes();
  EXPECT_GE(bytes, 3 * 5000 * 4);
  std::set<float*> buffers;
  for (int t = 0; t < 3; ++t) {
    float* p = pool.scratch(t, 5000);
    p[4999] = 1.0f;
    buffers.insert(p);
  }
  EXPECT_EQ(buffers.size(), 3u);
  EXPECT_EQ(pool.scratch_bytes(), bytes) << "a reserved size allocates nothing more";
  pool.reserve_scratch(100);
  EXPECT_EQ(pool.scratch_bytes(), bytes) << "a smaller reservation keeps the buffers";
}

}  // namespace
