// The float32 multiply-add peak of this CPU, measured: the denominator for "how close to the
// machine's limit is a frame". Spec sheets do not say what a shared VM's vCPU delivers, and hosts
// of the same kind differ (a Zen 4 host measured 115 GFLOPS per core, a Zen 3 host 86–102:
// perf_notes.md, docs/performance.md), so jfd3_bench measures it in the same run as the frames it
// relates it to.
//
// Each thread runs 12 independent chains of 8-wide FMAs (12 covers two FMA pipes of 4-cycle
// latency with room to spare) from registers, with no memory traffic; the threads start together
// and the wall time from start to the last one's end counts. Compiled with the engine's -march,
// so the vector width is what the engine's kernels get.
#pragma once

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <thread>
#include <vector>

namespace jfd3_tools {

// GFLOPS (2 per FMA lane) of `threads` threads together, best of `repeats` rounds of ~0.1 s.
inline double fma_peak_gflops(int threads, int repeats = 5) {
  typedef float V8 __attribute__((vector_size(32)));
  constexpr int64_t kIters = 20'000'000;  // × 12 FMAs: ~80 ms at 3 GHz
  constexpr int kChains = 12;
  double best = 0;
  for (int r = 0; r < repeats; ++r) {
    std::atomic<int> ready{0};
    std::atomic<bool> go{false};
    std::vector<float> sink(static_cast<std::size_t>(threads));
    std::vector<std::thread> pool;
    for (int t = 0; t < threads; ++t) {
      pool.emplace_back([&, t] {
        V8 acc[kChains];
        for (int c = 0; c < kChains; ++c) acc[c] = V8{} + 0.001f * static_cast<float>(c + t);
        V8 m = V8{} + 0.9999f, a = V8{} + 1e-6f;
        ready.fetch_add(1);
        while (!go.load(std::memory_order_acquire)) {
        }
        // Without -ffast-math the compiler may not reassociate these, so all 20 M steps run.
        for (int64_t k = 0; k < kIters; ++k) {
          for (int c = 0; c < kChains; ++c) acc[c] = acc[c] * m + a;
        }
        float s = 0;
        for (int c = 0; c < kChains; ++c) s += acc[c][0];
        sink[static_cast<std::size_t>(t)] = s;
      });
    }
    while (ready.load() < threads) {
    }
    const auto t0 = std::chrono::steady_clock::now();
    go.store(true, std::memory_order_release);
    for (auto& th : pool) th.join();
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    best = std::max(best, threads * static_cast<double>(kIters) * kChains * 16 / s * 1e-9);
  }
  return best;
}

}  // namespace jfd3_tools
