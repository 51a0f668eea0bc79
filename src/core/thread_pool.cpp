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

int64_t ThreadPool::pieces(int64_t n, int64_t grain) const {
  if (n <= 0) return 0;
  return threads_ <= 1 ? 1
                       : std::min<int64_t>(grains(n, grain), int64_t{threads_} * kPiecesPerThread);
}

int64_t ThreadPool::max_piece(int64_t n, int64_t grain) const {
  const int64_t p = pieces(n, grain);
  if (p <= 1) return std::max<int64_t>(n, 0);
  return std::min(n, (grains(n, grain) + p - 1) / p * std::max<int64_t>(grain, 1));
}

void ThreadPool::run(int64_t n, int64_t grain, Thunk thunk, void* ctx) {
  Job job;
  job.n = n;
  job.grain = std::max<int64_t>(grain, 1);
  job.grains = grains(n, grain);
  job.pieces = pieces(n, grain);
  job.thunk = thunk;
  job.ctx = ctx;
  uint32_t gen;
  {
    std::lock_guard<std::mutex> lock(mutex_);
    job_ = job;
    gen = static_cast<uint32_t>(generation_.load(std::memory_order_relaxed) + 1);
    done_pieces_.store(0, std::memory_order_relaxed);
    next_.store(uint64_t{gen} << 32, std::memory_order_relaxed);
    generation_.fetch_add(1, std::memory_order_release);
  }
  wake_.notify_all();
  work(0, gen, job);
  const auto all_done = [&] { return done_pieces_.load(std::memory_order_acquire) == job.pieces; };
  if (spin_until(all_done)) return;
  std::unique_lock<std::mutex> lock(mutex_);
  done_.wait(lock, all_done);
}

void ThreadPool::work(int thread, uint32_t generation, const Job& job) {
  uint64_t c = next_.load(std::memory_order_acquire);
  for (;;) {
    if (static_cast<uint32_t>(c >> 32) != generation) return;  // a newer job: this one is done
    const int64_t piece = static_cast<int64_t>(c & 0xffffffffu);
    if (piece >= job.pieces) return;
    if (!next_.compare_exchange_weak(c, c + 1, std::memory_order_acq_rel)) continue;
    int64_t ub, ue;
    chunk_range(job.grains, static_cast<int>(job.pieces), static_cast<int>(piece), &ub, &ue);
    job.thunk(job.ctx, thread, ub * job.grain, std::min(job.n, ue * job.grain));
    if (done_pieces_.fetch_add(1, std::memory_order_acq_rel) + 1 == job.pieces) {
      // The last piece: wake the caller if it stopped spinning. Taking the mutex orders this
      // after its check of the count, so the notification cannot fall between check and wait.
      { std::lock_guard<std::mutex> lock(mutex_); }
      done_.notify_one();
    }
    c = next_.load(std::memory_order_acquire);
  }
}

void ThreadPool::grow(Scratch& s, int64_t floats) {
  if (floats <= s.capacity) return;
  // Rounded up to whole cache lines, as aligned_alloc requires a multiple of the alignment.
  const std::size_t bytes = (static_cast<std::size_t>(floats) * sizeof(float) + 63) / 64 * 64;
  s.data.reset(static_cast<float*>(std::aligned_alloc(64, bytes)));
  if (!s.data) {
    s.capacity = 0;
    throw std::bad_alloc();
  }
  s.capacity = static_cast<int64_t>(bytes / sizeof(float));
}

void ThreadPool::reserve_scratch(int64_t floats) {
  for (Scratch& s : scratch_) grow(s, floats);
}

float* ThreadPool::scratch(int thread, int64_t floats) {
  Scratch& s = scratch_[static_cast<std::size_t>(thread)];
  grow(s, floats);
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
    spin_until([&] {
      return stop_.load(std::memory_order_relaxed) ||
             generation_.load(std::memory_order_acquire) != seen;
    });
    Job job;
    {
      std::unique_lock<std::mutex> lock(mutex_);
      wake_.wait(lock, [&] { return stop_ || generation_ != seen; });
      if (stop_) return;
      seen = generation_;
      job = job_;
    }
    work(index, static_cast<uint32_t>(seen), job);
  }
}

}  // namespace jfd3
