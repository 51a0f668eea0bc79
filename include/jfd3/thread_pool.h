// The engine's one explicit thread pool, owned by the Detector and sized by a parameter.
//
// parallel_for(n, fn) splits [0, n) into at most `threads` contiguous chunks and runs
// fn(begin, end) on each, the calling thread taking the first chunk; it returns when all are done.
// Workers sleep on a condition variable between calls. A pool of 1 thread runs everything inline.
// parallel_for itself allocates nothing, so kernels may use it in the frame loop.
#pragma once

#include <algorithm>
#include <condition_variable>
#include <cstdint>
#include <functional>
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
    auto thunk = [](void* ctx, int64_t b, int64_t e) { (*static_cast<F*>(ctx))(b, e); };
    run(n, chunks, thunk, const_cast<void*>(static_cast<const void*>(&fn)));
  }

 private:
  using Thunk = void (*)(void*, int64_t, int64_t);
  void run(int64_t n, int chunks, Thunk thunk, void* ctx);
  void worker_loop(int index);

  int threads_ = 1;
  std::vector<std::thread> workers_;
  std::mutex mutex_;
  std::condition_variable wake_;
  std::condition_variable done_;
  // The job, protected by mutex_.
  uint64_t generation_ = 0;
  int64_t job_n_ = 0;
  int job_chunks_ = 0;
  int pending_ = 0;
  Thunk job_thunk_ = nullptr;
  void* job_ctx_ = nullptr;
  bool stop_ = false;
};

}  // namespace jfd3
