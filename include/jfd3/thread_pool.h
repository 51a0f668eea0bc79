// The engine's one explicit thread pool, owned by the Detector and sized by a parameter.
//
// parallel_for(n, fn) splits [0, n) into at most `threads` contiguous chunks and runs
// fn(begin, end) on each, the calling thread taking the first chunk; it returns when all are done.
// Between calls workers spin for a short while (100 µs) before they sleep on a condition
// variable, and the caller spins the same way before it sleeps waiting for them: a frame makes
// several hundred parallel_for calls a few tens of microseconds apart, and a futex sleep/wake on
// each of them cost more than the second thread gained on the small stages (docs/performance.md).
// A pool of 1 thread runs everything inline.
// parallel_for itself allocates nothing, so kernels may use it in the frame loop.
//
// Chunk c of a call always runs on thread c (0 = the caller), so parallel_for_chunks hands each
// chunk its index and scratch(c, n) is that thread's private buffer for the call: kernels tile
// their temporaries (im2col columns) through it instead of owning a whole-map buffer each (those
// buffers were 85 MB of the detector's 313 MB peak RSS at 640×512, docs/performance.md).
#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <cstdlib>
#include <functional>
#include <memory>
#include <mutex>
#include <thread>
#include <type_traits>
#include <vector>

namespace jfd3 {

class ThreadPool {
 public:
  // threads <= 0 means all hardware threads.
  explicit ThreadPool(int threads = 1);
  ~ThreadPool();
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  int size() const { return threads_; }

  // Runs fn(begin, end) over [0, n) in chunks of at least `grain` items.
  template <typename Fn>
  void parallel_for(int64_t n, Fn&& fn, int64_t grain = 1) {
    if (n <= 0) return;
    const int64_t max_chunks = grain > 0 ? (n + grain - 1) / grain : n;
    const int chunks = static_cast<int>(std::min<int64_t>(threads_, max_chunks));
    if (chunks <= 1) {
      fn(int64_t{0}, n);
      return;
    }
    // A non-owning reference to the callable: run() returns only after every chunk finished.
    using F = std::remove_reference_t<Fn>;
    auto thunk = [](void* ctx, int, int64_t b, int64_t e) { (*static_cast<F*>(ctx))(b, e); };
    run(n, chunks, thunk, const_cast<void*>(static_cast<const void*>(&fn)));
  }

  // As parallel_for, but fn(chunk, begin, end) also gets the chunk's index (< size()).
  template <typename Fn>
  void parallel_for_chunks(int64_t n, Fn&& fn, int64_t grain = 1) {
    if (n <= 0) return;
    const int64_t max_chunks = grain > 0 ? (n + grain - 1) / grain : n;
    const int chunks = static_cast<int>(std::min<int64_t>(threads_, max_chunks));
    if (chunks <= 1) {
      fn(0, int64_t{0}, n);
      return;
    }
    using F = std::remove_reference_t<Fn>;
    auto thunk = [](void* ctx, int c, int64_t b, int64_t e) { (*static_cast<F*>(ctx))(c, b, e); };
    run(n, chunks, thunk, const_cast<void*>(static_cast<const void*>(&fn)));
  }

  // Thread `chunk`'s scratch of at least `floats` floats (64-byte aligned, contents unspecified).
  // Grows only when a larger request comes, i.e. during the first frame of a new input size;
  // a steady frame loop allocates nothing here. Valid until the next call with the same chunk.
  float* scratch(int chunk, int64_t floats);
  // Bytes held by all scratch buffers (docs/performance.md reports it).
  int64_t scratch_bytes() const;

 private:
  using Thunk = void (*)(void*, int, int64_t, int64_t);
  struct FreeDeleter {
    void operator()(float* p) const { std::free(p); }
  };
  struct Scratch {
    std::unique_ptr<float[], FreeDeleter> data;
    int64_t capacity = 0;
  };
  void run(int64_t n, int chunks, Thunk thunk, void* ctx);
  void worker_loop(int index);

  int threads_ = 1;
  std::vector<std::thread> workers_;
  std::vector<Scratch> scratch_;  // one per thread, sized at construction, never resized
  std::mutex mutex_;
  std::condition_variable wake_;
  std::condition_variable done_;
  // The job, protected by mutex_.
  // Written under mutex_; atomic so that the spinning phases may read them without it.
  std::atomic<uint64_t> generation_{0};
  int64_t job_n_ = 0;
  int job_chunks_ = 0;
  std::atomic<int> pending_{0};
  Thunk job_thunk_ = nullptr;
  void* job_ctx_ = nullptr;
  std::atomic<bool> stop_{false};
};

}  // namespace jfd3
