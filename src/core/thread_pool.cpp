#include "jfd3/thread_pool.h"

#include <algorithm>
#include <chrono>
#include <new>

namespace jfd3 {
namespace {

// Chunk i of `chunks` over [0, n): sizes differ by at most one.
void chunk_range(int64_t n, int chunks, int i, int64_t* begin, int64_t* end) {
  const int64_t base = n / chunks, extra = n % chunks;
  *begin = i * base + std::min<int64_t>(i, extra);
  *end = *begin + base + (i < extra ? 1 : 0);
}

// How long a worker (or the waiting caller) polls before it blocks. Long enough to bridge the gap
// between two kernels of a frame, short enough that an idle detector leaves the CPU at once.
constexpr auto kSpin = std::chrono::microseconds(100);

inline void cpu_relax() {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_ia32_pause();
#elif defined(__aarch64__)
  asm volatile("yield");
#endif
}

// Polls done() for up to kSpin; true if it became true.
template <typename Done>
bool spin_until(Done done) {
  const auto until = std::chrono::steady_clock::now() + kSpin;
  for (;;) {
    for (int k = 0; k < 64; ++k) {
      if (done()) return true;
      cpu_relax();
    }
    if (std::chrono::steady_clock::now() >= until) return false;
  }
}

}  // namespace

ThreadPool::ThreadPool(int threads) {
  if (threads <= 0) threads = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  threads_ = threads;
  scratch_.resize(static_cast<std::size_t>(threads_));
  for (int i = 1; i < threads_; ++i) workers_.emplace_back([this, i] { worker_loop(i); });
}

ThreadPool::~ThreadPool() {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    stop_ = true;
  }
  wake_.notify_all();
  for (auto& t : workers_) t.join();
}

void ThreadPool::run(int64_t n, int chunks, Thunk thunk, void* ctx) {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    job_n_ = n;
    job_chunks_ = chunks;
    job_thunk_ = thunk;
    job_ctx_ = ctx;
    pending_ = chunks - 1;
    ++generation_;
  }
  wake_.notify_all();
  int64_t b, e;
  chunk_range(n, chunks, 0, &b, &e);
  thunk(ctx, 0, b, e);
  if (spin_until([this] { return pending_.load(std::memory_order_acquire) == 0; })) return;
  std::unique_lock<std::mutex> lock(mutex_);
  done_.wait(lock, [this] { return pending_ == 0; });
}

float* ThreadPool::scratch(int chunk, int64_t floats) {
  Scratch& s = scratch_[static_cast<std::size_t>(chunk)];
  if (floats > s.capacity) {
    // Rounded up to whole cache lines, as aligned_alloc requires a multiple of the alignment.
    const std::size_t bytes = (static_cast<std::size_t>(floats) * sizeof(float) + 63) / 64 * 64;
    s.data.reset(static_cast<float*>(std::aligned_alloc(64, bytes)));
    if (!s.data) throw std::bad_alloc();
    s.capacity = static_cast<int64_t>(bytes / sizeof(float));
  }
  return s.data.get();
}

int64_t ThreadPool::scratch_bytes() const {
  int64_t total = 0;
  for (const Scratch& s : scratch_) total += s.capacity * static_cast<int64_t>(sizeof(float));
  return total;
}

void ThreadPool::worker_loop(int index) {
  uint64_t seen = 0;
  for (;;) {
    int64_t n;
    int chunks;
    Thunk thunk;
    void* ctx;
    spin_until([&] {
      return stop_.load(std::memory_order_relaxed) ||
             generation_.load(std::memory_order_acquire) != seen;
    });
    {
      std::unique_lock<std::mutex> lock(mutex_);
      wake_.wait(lock, [&] { return stop_ || generation_ != seen; });
      if (stop_) return;
      seen = generation_;
      n = job_n_;
      chunks = job_chunks_;
      thunk = job_thunk_;
      ctx = job_ctx_;
    }
    if (index < chunks) {
      int64_t b, e;
      chunk_range(n, chunks, index, &b, &e);
      thunk(ctx, index, b, e);
      std::lock_guard<std::mutex> lock(mutex_);
      if (--pending_ == 0) done_.notify_one();
    }
  }
}

}  // namespace jfd3
